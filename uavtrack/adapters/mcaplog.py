"""MCAP adapter: a writer that always leaves a whole file under the final name, and a tolerant reader.

Writer: zstd chunks of 1 MiB, chunk and data CRCs on, protobuf Foxglove schemas registered once
per type, JSON channels with a JSON schema, raw channels (e.g. MAVLink bytes). It writes to
``NAME.part`` and renames on :meth:`close`; :meth:`abort` removes the partial file.

Reader: :func:`read_messages` validates CRCs and, when the file has no usable summary (a
recorder that crashed), falls back to a forward scan that recovers every complete message
(the default indexed reader yields none of them; docs/field-notes.md).
"""

from __future__ import annotations

import json
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

from google.protobuf.message import DecodeError, Message
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from uavtrack import __version__
from uavtrack.errors import LogError, UavtrackError


class McapLogWriter:
    """Write an MCAP log safely (``.part`` then rename). Times are integer nanoseconds."""

    def __init__(self, path: str | Path, profile: str = ""):
        self.path = Path(path)
        self.part = self.path.with_name(self.path.name + ".part")
        try:
            if self.path.is_dir():
                raise UavtrackError(f"{self.path}: is a directory, not an output file")
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._f = open(self.part, "wb")
        except OSError as e:
            raise UavtrackError(f"{self.path}: cannot write: {e.strerror or e}") from None
        self._w = Writer(self._f, chunk_size=1024 * 1024, compression=CompressionType.ZSTD, enable_crcs=True,
                         enable_data_crcs=True)
        self._w.start(profile=profile, library=f"uavtrack {__version__}")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self._bulk: list = []
        self._bulk_bytes = 0
        self._closed = False
        self._renamed = False  # the whole file is under its final name

    # -- channels ---------------------------------------------------------------------------
    def _schema_proto(self, msg_type: type[Message]) -> int:
        name = msg_type.DESCRIPTOR.full_name
        if name not in self._schemas:
            fds = build_file_descriptor_set(msg_type)
            self._schemas[name] = self._w.register_schema(name=name, encoding="protobuf",
                                                          data=fds.SerializeToString())
        return self._schemas[name]

    def _schema_json(self, name: str, schema: dict[str, Any]) -> int:
        key = "json:" + name
        if key not in self._schemas:
            self._schemas[key] = self._w.register_schema(name=name, encoding="jsonschema",
                                                         data=json.dumps(schema).encode())
        return self._schemas[key]

    def _channel(self, topic: str, schema_id: int, encoding: str) -> int:
        if topic not in self._channels:
            self._channels[topic] = self._w.register_channel(topic=topic, message_encoding=encoding,
                                                             schema_id=schema_id)
        return self._channels[topic]

    def _write(self, topic: str, channel_id: int, data: bytes, log_time_ns: int, publish_time_ns: int | None) -> None:
        seq = self._seq.get(topic, 0)
        self._seq[topic] = seq + 1
        self._w.add_message(channel_id=channel_id, log_time=int(log_time_ns), data=data,
                            publish_time=int(log_time_ns if publish_time_ns is None else publish_time_ns),
                            sequence=seq)

    # -- messages ---------------------------------------------------------------------------
    def write_proto(self, topic: str, msg: Message, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        cid = self._channel(topic, self._schema_proto(type(msg)), "protobuf")
        self._write(topic, cid, msg.SerializeToString(), log_time_ns, publish_time_ns)

    def write_json(self, topic: str, obj: Any, log_time_ns: int, schema_name: str, schema: dict[str, Any],
                   encoded: bytes | None = None) -> None:
        """``obj`` as JSON (or ``encoded``, the caller's own encoding of it)."""
        cid = self._channel(topic, self._schema_json(schema_name, schema), "json")
        data = encoded if encoded is not None else json.dumps(obj, separators=(",", ":")).encode()
        self._write(topic, cid, data, log_time_ns, None)

    def write_raw(self, topic: str, data: bytes, log_time_ns: int, encoding: str) -> None:
        """Schemaless channel (e.g. raw MAVLink 2 frames, ``encoding="mavlink2"``)."""
        cid = self._channel(topic, 0, encoding)
        self._write(topic, cid, data, log_time_ns, None)

    def write_bulk_copy(self, m: "LogMessage", batch_bytes: int = 4 << 20) -> None:
        """Copy a bulky message (an image) so that it lands in chunks of its own, batched up to
        ``batch_bytes``: readers that want only the small topics then skip those chunks entirely.
        Each batch also closes the chunk of small messages in progress; 4 MiB (~18 frame sets of
        the recorded cameras) keeps the chunk count, and the summary's chunk index the writer
        holds until it finishes (an entry per chunk), 4x smaller than 1 MiB does."""
        self._bulk.append(m)
        self._bulk_bytes += len(m.data)
        if self._bulk_bytes >= batch_bytes:
            self._flush_bulk()

    def _flush_bulk(self) -> None:
        if not self._bulk:
            return
        self._w.flush()  # close the chunk of small messages in progress
        # JPEG does not compress: the image chunks are stored uncompressed (zstd on them is time for
        # almost no size). The python mcap Writer has no per-chunk option; its
        # compression attribute is switched for these chunks only
        attr = "_Writer__compression"
        saved = getattr(self._w, attr, None)
        if saved is not None:
            setattr(self._w, attr, CompressionType.NONE)
        try:
            for b in self._bulk:
                self.write_copy(b)
            self._w.flush()
        finally:
            if saved is not None:
                setattr(self._w, attr, saved)
        self._bulk, self._bulk_bytes = [], 0

    def write_copy(self, m: "LogMessage") -> None:
        """Copy a message read from another log, with its schema, unchanged."""
        if m.topic not in self._channels:
            sid = 0
            if m.schema_name:
                key = f"copy:{m.schema_encoding}:{m.schema_name}"
                if key not in self._schemas:
                    self._schemas[key] = self._w.register_schema(name=m.schema_name, encoding=m.schema_encoding,
                                                                 data=m.schema_data)
                sid = self._schemas[key]
            self._channel(m.topic, sid, m.encoding)
        self._write(m.topic, self._channels[m.topic], m.data, m.log_time_ns, None)

    def attach(self, name: str, data: bytes, media_type: str, log_time_ns: int = 0) -> None:
        self._w.add_attachment(create_time=0, log_time=int(log_time_ns), name=name, media_type=media_type, data=data)

    def metadata(self, name: str, values: dict[str, str]) -> None:
        self._w.add_metadata(name, {k: str(v) for k, v in values.items()})

    # -- lifetime ---------------------------------------------------------------------------
    def close(self) -> Path:
        """Finish the file (summary, index), fsync it and move it to its final name."""
        if self._closed:
            return self.path
        self._flush_bulk()
        self._closed = True
        self._w.finish()
        self._f.flush()
        os.fsync(self._f.fileno())
        self._f.close()
        os.replace(self.part, self.path)
        self._renamed = True
        return self.path

    def abort(self) -> None:
        """Drop the partial file; nothing is left under the final name. Also after a :meth:`close`
        that was interrupted (a signal while the summary was written): only a renamed, whole file
        is kept."""
        if self._renamed:
            return
        self._closed = True
        try:
            self._f.close()
        except (OSError, ValueError):  # closed already, or a write interrupted mid-buffer
            pass
        finally:
            self.part.unlink(missing_ok=True)

    def __enter__(self) -> "McapLogWriter":
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LogMessage:
    topic: str
    schema_name: str
    encoding: str
    log_time_ns: int
    data: bytes
    schema_encoding: str = ""
    schema_data: bytes = b""


@dataclass
class ReadReport:
    """What a read recovered: message count, whether the file was complete, the problem if not, and
    the log-time ranges [ns] of the chunks that were damaged and skipped (the read goes on past them)."""

    messages: int = 0
    complete: bool = True
    problem: str = ""
    lost_ns: list[tuple[int, int]] = field(default_factory=list)

    def damaged(self, problem: str, lost: tuple[int, int] | None = None) -> None:
        self.complete = False
        if not self.problem:
            self.problem = problem[:200]
        if lost is not None:
            self.lost_ns.append(lost)

    @property
    def lost_s(self) -> float:
        """Log time covered by the skipped chunks [s]."""
        return sum(max(b - a, 0) for a, b in self.lost_ns) * 1e-9


# A damaged file has been seen to raise mcap's own errors, struct.error, CRC ValueErrors, zstd/lz4
# errors, OverflowError, protobuf DecodeError: they share no base class but Exception.
_READ_ERRORS = (McapError, struct.error, ValueError, EOFError, OverflowError, DecodeError, MemoryError,
                Exception)


def _check_magic(path: Path) -> None:
    try:
        with open(path, "rb") as f:
            head = f.read(8)
    except FileNotFoundError:
        raise LogError(f"{path}: file not found") from None
    except OSError as e:
        raise LogError(f"{path}: cannot read: {e.strerror}") from None
    if head != b"\x89MCAP0\r\n":
        raise LogError(f"{path}: not an MCAP file (bad magic)")


_MAGIC = b"\x89MCAP0\r\n"
_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_DATA_END = 0x03, 0x04, 0x05, 0x06, 0x0F
_MAX_CHUNK = 1 << 31  # a chunk header claiming more than this is damage, not data


class _Body:
    """Little-endian field reader over a record body (raises struct.error / ValueError past its end)."""

    def __init__(self, data: bytes | memoryview, pos: int = 0):
        self.d, self.p = data, pos

    def u16(self) -> int:
        v = struct.unpack_from("<H", self.d, self.p)[0]
        self.p += 2
        return v

    def u32(self) -> int:
        v = struct.unpack_from("<I", self.d, self.p)[0]
        self.p += 4
        return v

    def u64(self) -> int:
        v = struct.unpack_from("<Q", self.d, self.p)[0]
        self.p += 8
        return v

    def raw(self, n: int) -> bytes:
        if self.p + n > len(self.d):
            raise ValueError("field past the record's end")
        v = bytes(self.d[self.p:self.p + n])
        self.p += n
        return v

    def text(self) -> str:
        return self.raw(self.u32()).decode()


def _chunk_data(body: bytes | memoryview) -> tuple[int, int, bytes]:
    """(message start, message end, records) of a chunk record's body, decompressed and CRC-checked."""
    import zlib

    b = _Body(body)
    t0, t1, size, crc = b.u64(), b.u64(), b.u64(), b.u32()
    comp = b.text()
    payload = b.raw(b.u64())
    if size > _MAX_CHUNK:
        raise ValueError("implausible chunk size")
    if comp == "zstd":
        import zstandard

        data = zstandard.ZstdDecompressor().decompress(payload, max_output_size=size)
    elif comp == "":
        data = payload
    elif comp == "lz4":
        import lz4.frame

        data = lz4.frame.decompress(payload)
    else:
        raise ValueError(f"unknown compression {comp!r}")
    if crc and zlib.crc32(data) != crc:
        raise ValueError("chunk CRC mismatch")
    return t0, t1, data


def _chunk_times(body: bytes | memoryview) -> tuple[int, int] | None:
    try:
        t0, t1 = struct.unpack_from("<QQ", body, 0)
    except struct.error:
        return None
    return (t0, t1) if t0 <= t1 else None


def _plausible_chunk(buf: memoryview, pos: int, size: int) -> bool:
    """Whether a chunk record plausibly starts at ``pos`` (to resynchronise after damage)."""
    try:
        ln, t0, t1, usize, _crc, n = struct.unpack_from("<QQQQII", buf, pos + 1)
    except struct.error:
        return False
    if pos + 9 + ln > size or usize > _MAX_CHUNK or t0 > t1 or n > 4:
        return False
    return bytes(buf[pos + 41:pos + 41 + n]) in (b"", b"zstd", b"lz4")


def read_messages(path: str | Path, topics: set[str] | None = None,
                  report: ReadReport | None = None) -> Iterator[LogMessage]:
    """Yield the messages of a log in file order, validating chunk CRCs, by a forward scan.

    A truncated file yields every complete message before the cut. A damaged chunk is skipped,
    its time range recorded in ``report.lost_ns``, and the scan goes on with the next record (by
    the damaged record's length, or, where that is damaged too, at the next plausible chunk
    header): one bad chunk never costs the rest of the log. A file that is not MCAP raises
    :class:`LogError`.
    """
    import mmap

    p = Path(path)
    _check_magic(p)
    rep = report if report is not None else ReadReport()
    schemas: dict[int, tuple[str, str, bytes]] = {}
    channels: dict[int, tuple[str, int, str]] = {}

    def records(data: bytes | memoryview) -> Iterator[LogMessage]:
        pos, end = 0, len(data)
        while pos + 9 <= end:
            op = data[pos]
            ln = struct.unpack_from("<Q", data, pos + 1)[0]
            if pos + 9 + ln > end:
                raise ValueError("record past the end of its chunk")
            body = data[pos + 9:pos + 9 + ln]
            pos += 9 + ln
            if op == _OP_SCHEMA:
                b = _Body(body)
                sid, name, enc = b.u16(), b.text(), b.text()
                schemas[sid] = (name, enc, b.raw(b.u32()))
            elif op == _OP_CHANNEL:
                b = _Body(body)
                cid, sid, topic, enc = b.u16(), b.u16(), b.text(), b.text()
                channels[cid] = (topic, sid, enc)
            elif op == _OP_MESSAGE:
                cid = struct.unpack_from("<H", body, 0)[0]
                ch = channels.get(cid)
                if ch is None or (topics is not None and ch[0] not in topics):
                    continue
                sc = schemas.get(ch[1], ("", "", b""))
                rep.messages += 1
                yield LogMessage(ch[0], sc[0], ch[2], struct.unpack_from("<Q", body, 6)[0], bytes(body[22:]),
                                 sc[1], sc[2])

    with open(p, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        if size <= len(_MAGIC):
            rep.damaged("empty file")
            return
        mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        buf = memoryview(mm)
        try:
            pos = len(_MAGIC)
            while pos + 9 <= size:
                op = buf[pos]
                ln = struct.unpack_from("<Q", buf, pos + 1)[0]
                if op == 0 or op > 0x7F or pos + 9 + ln > size:
                    if op == _OP_CHUNK and pos + 9 + ln > size and ln < _MAX_CHUNK:
                        rep.damaged("truncated: the last chunk is incomplete")  # a recorder that stopped
                        break
                    nxt = pos + 1
                    while True:  # resynchronise on the next plausible chunk header
                        nxt = mm.find(b"\x06", nxt)
                        if nxt < 0 or _plausible_chunk(buf, nxt, size):
                            break
                        nxt += 1
                    rep.damaged(f"damaged record at byte {pos}" + ("" if nxt >= 0 else "; nothing readable after it"))
                    if nxt < 0:
                        break
                    pos = nxt
                    continue
                body = buf[pos + 9:pos + 9 + ln]
                pos += 9 + ln
                try:
                    if op == _OP_CHUNK:
                        _, _, data = _chunk_data(body)
                        yield from records(data)
                    elif op in (_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE):
                        yield from records(buf[pos - 9 - ln:pos])
                    elif op == _OP_DATA_END:
                        break
                except _READ_ERRORS as e:  # noqa: BLE001 - skip the damaged record, go on
                    rep.damaged(f"{type(e).__name__}: {e}", _chunk_times(body) if op == _OP_CHUNK else None)
                finally:
                    body.release()
            if rep.complete and not is_complete(p):
                rep.damaged("truncated: no footer")
        finally:
            try:
                buf.release()
                mm.close()
            except BufferError:  # a consumer stopped mid-chunk and still holds a view: closed when collected
                pass


def read_messages_fast(path: str | Path, topics: set[str] | None,
                       report: ReadReport | None = None) -> Iterator[LogMessage]:
    """The messages on ``topics`` (None: all) of a *complete* file, in file order, fast: only the chunks that
    hold those channels (from the summary's chunk index) are read, CRC-checked and decompressed, and
    their records are walked with ``struct`` instead of mcap's per-record objects (much faster for a
    reader that wants a few topics of a big log). Falls back to :func:`read_messages` for a file
    without a usable summary."""
    import zlib

    import zstandard

    p = Path(path)
    _check_magic(p)
    if not is_complete(p):
        yield from read_messages(p, topics, report)
        return
    rep = report if report is not None else ReadReport()
    with open(p, "rb") as f:
        try:
            summary = make_reader(f).get_summary()
        except _READ_ERRORS:  # noqa: BLE001
            summary = None
        if summary is None or not summary.chunk_indexes:
            yield from read_messages(p, topics, report)
            return
        wanted = {cid: ch for cid, ch in summary.channels.items() if topics is None or ch.topic in topics}
        info = {cid: (ch.topic, summary.schemas[ch.schema_id] if ch.schema_id in summary.schemas else None,
                      ch.message_encoding) for cid, ch in wanted.items()}
        # only where the wanted chunks are: the summary's chunk index (per chunk, an offset per
        # channel) grows with the log and is dropped here
        chunks = [(ci.chunk_start_offset, ci.chunk_length, (ci.message_start_time, ci.message_end_time))
                  for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
                  if wanted.keys() & ci.message_index_offsets.keys()]
        del summary
        dctx = zstandard.ZstdDecompressor()
        unpack_q, unpack_h = struct.Struct("<Q").unpack_from, struct.Struct("<H").unpack_from
        for start, length, times in chunks:
            f.seek(start)
            rec = f.read(length)
            try:
                # chunk: opcode, length, start, end, uncompressed size, crc, compression, records
                o = 9 + 16
                size = unpack_q(rec, o)[0]
                crc = struct.unpack_from("<I", rec, o + 8)[0]
                n = struct.unpack_from("<I", rec, o + 12)[0]
                comp = rec[o + 16:o + 16 + n].decode()
                o = o + 16 + n
                ln = unpack_q(rec, o)[0]
                payload = rec[o + 8:o + 8 + ln]
                if comp == "zstd":
                    data = dctx.decompress(payload, max_output_size=size)
                elif comp == "":
                    data = payload
                else:
                    import lz4.frame

                    data = lz4.frame.decompress(payload)
                if crc and zlib.crc32(data) != crc:
                    raise ValueError("chunk CRC mismatch")
            except (struct.error, ValueError, zstandard.ZstdError, UnicodeDecodeError) as e:
                # skip the damaged chunk (the summary's index says where the next one is), go on
                rep.damaged(f"{type(e).__name__}: {e}", times)
                continue
            pos, end = 0, len(data)
            while pos + 9 <= end:
                op = data[pos]
                rl = unpack_q(data, pos + 1)[0]
                if op == 0x05:
                    cid = unpack_h(data, pos + 9)[0]
                    if cid in info:
                        topic, sc, enc = info[cid]
                        rep.messages += 1
                        yield LogMessage(topic, sc.name if sc else "", enc, unpack_q(data, pos + 15)[0],
                                         bytes(data[pos + 31:pos + 9 + rl]), sc.encoding if sc else "",
                                         sc.data if sc else b"")
                pos += 9 + rl


def _read_extras(p: Path, record_type: type, indexed) -> list:  # noqa: ANN001
    """Attachment or metadata records: from the index of a complete file (``indexed(reader)``),
    else by a forward scan, so a truncated file still gives those before the cut."""
    _check_magic(p)
    if is_complete(p):
        try:
            with open(p, "rb") as f:
                return list(indexed(make_reader(f)))
        except _READ_ERRORS:  # noqa: BLE001 - fall back to the forward scan
            pass
    out = []
    with open(p, "rb") as f:
        reader = StreamReader(f, skip_magic=False, emit_chunks=False, validate_crcs=True,
                              record_size_limit=max(p.stat().st_size, 1024))
        try:
            for rec in reader.records:
                if isinstance(rec, record_type):
                    out.append(rec)
        except _READ_ERRORS:  # noqa: BLE001 - keep what came before the damage
            pass
    return out


def read_attachments(path: str | Path) -> dict[str, bytes]:
    """Attachments by name (see :func:`_read_extras`)."""
    from mcap.records import Attachment

    return {a.name: a.data for a in _read_extras(Path(path), Attachment, lambda r: r.iter_attachments())}


def read_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """Metadata records by name (see :func:`_read_extras`)."""
    from mcap.records import Metadata

    out: dict[str, dict[str, str]] = {}
    for rec in _read_extras(Path(path), Metadata, lambda r: r.iter_metadata()):
        out.setdefault(rec.name, {}).update(rec.metadata)
    return out


def is_complete(path: str | Path) -> bool:
    """True if the file ends with the MCAP footer magic (a finished write)."""
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            if f.tell() < 16:
                return False
            f.seek(-8, os.SEEK_END)
            return f.read(8) == b"\x89MCAP0\r\n"
    except OSError:
        return False


def summary_topics(path: str | Path) -> dict[str, tuple[str, int]]:
    """{topic: (schema name, message count)} from the summary of a complete file."""
    p = Path(path)
    _check_magic(p)
    with open(p, "rb") as f:
        try:
            s = make_reader(f).get_summary()
        except _READ_ERRORS as e:  # noqa: BLE001
            raise LogError(f"{p}: unreadable summary: {type(e).__name__}") from None
    if s is None:
        raise LogError(f"{p}: no summary (unfinished or truncated file)")
    counts = s.statistics.channel_message_counts if s.statistics else {}
    out = {}
    for cid, ch in s.channels.items():
        sc = s.schemas.get(ch.schema_id)
        out[ch.topic] = (sc.name if sc else "", counts.get(cid, 0))
    return out


def log_time_span(path: str | Path) -> tuple[int, int] | None:
    """(first, last) message log time [ns] from a complete file's summary statistics, else None."""
    p = Path(path)
    if not is_complete(p):
        return None
    with open(p, "rb") as f:
        try:
            s = make_reader(f).get_summary()
        except _READ_ERRORS:  # noqa: BLE001
            return None
    if s is None or s.statistics is None or not s.statistics.message_count:
        return None
    return int(s.statistics.message_start_time), int(s.statistics.message_end_time)
