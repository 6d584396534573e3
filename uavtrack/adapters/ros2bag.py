"""ROS 2 bag adapter (mcap-ros2-support): which files a bag is, whether an MCAP is one, CDR decoding.

rosbag2's MCAP storage writes the profile ``ros2``, schemas of encoding ``ros2msg`` (the message's
.msg text with its dependencies) and messages of encoding ``cdr``; a bag is a folder holding
``metadata.yaml`` and one or more ``.mcap`` files (``relative_file_paths``), or one ``.mcap``.
Messages are read by :mod:`uavtrack.adapters.mcaplog` (damage-tolerant) and decoded here.
"""

from __future__ import annotations

import struct
from pathlib import Path
from types import SimpleNamespace
from typing import Callable

from uavtrack.adapters.mcaplog import LogMessage
from uavtrack.errors import LogError

_MAGIC = b"\x89MCAP0\r\n"


def bag_files(path: str | Path) -> list[Path]:
    """The MCAP files of a bag: a folder's (from its ``metadata.yaml``, else every ``*.mcap`` in it,
    sorted), or the file itself."""
    p = Path(path)
    if not p.is_dir():
        return [p]
    meta = p / "metadata.yaml"
    files: list[Path] = []
    if meta.exists():
        import yaml

        try:
            info = yaml.safe_load(meta.read_text(encoding="utf-8")) or {}
            rel = info.get("rosbag2_bagfile_information", {}).get("relative_file_paths", [])
            files = [p / str(r) for r in rel if str(r).endswith(".mcap")]
        except (yaml.YAMLError, AttributeError, OSError) as e:
            raise LogError(f"{meta}: not a rosbag2 metadata file: {str(e).splitlines()[0]}") from None
        storage = (info.get("rosbag2_bagfile_information", {}) or {}).get("storage_identifier", "mcap")
        if storage != "mcap":
            raise LogError(f"{p}: a rosbag2 bag in {storage!r} storage: uavtrack reads the mcap storage "
                           f"(convert with `ros2 bag convert`)")
    if not files:
        files = sorted(p.glob("*.mcap"))
    if not files:
        raise LogError(f"{p}: a folder without .mcap files (not a rosbag2 MCAP bag)")
    missing = [f for f in files if not f.exists()]
    if missing:
        raise LogError(f"{p}: metadata.yaml names {missing[0].name}, which is not there")
    return files


def mcap_profile(path: str | Path) -> str:
    """The profile in an MCAP file's header record ('' when it has none or it cannot be read)."""
    try:
        with open(path, "rb") as f:
            head = f.read(4096)
    except OSError:
        return ""
    if not head.startswith(_MAGIC) or len(head) < len(_MAGIC) + 13 or head[len(_MAGIC)] != 0x01:
        return ""
    pos = len(_MAGIC) + 9
    n = struct.unpack_from("<I", head, pos)[0]
    return head[pos + 4:pos + 4 + n].decode(errors="replace") if n < 256 else ""


def is_ros2_bag(path: str | Path) -> bool:
    """A folder bag, or an MCAP file whose profile is ``ros2``."""
    p = Path(path)
    if p.is_dir():
        return True
    return mcap_profile(p) == "ros2"


class Ros2Decoder:
    """CDR messages to attribute namespaces (``msg.header.stamp.sec`` ...), one decoder per schema."""

    def __init__(self) -> None:
        from mcap_ros2.decoder import DecoderFactory

        self._factory = DecoderFactory()
        self._decoders: dict[tuple[str, bytes], Callable[[bytes], SimpleNamespace] | None] = {}

    def decode(self, m: LogMessage) -> SimpleNamespace:
        """The decoded message; ValueError when it is not a decodable ROS 2 message."""
        if m.encoding != "cdr" or m.schema_encoding != "ros2msg":
            raise ValueError(f"{m.topic}: not a ROS 2 message ({m.encoding}/{m.schema_encoding})")
        key = (m.schema_name, m.schema_data)
        if key not in self._decoders:
            from mcap.records import Schema

            try:
                # mcap_ros2's factory caches decoders by schema id: one id per distinct schema here
                self._decoders[key] = self._factory.decoder_for(
                    "cdr", Schema(id=len(self._decoders) + 1, name=m.schema_name, encoding="ros2msg", data=m.schema_data))
            except Exception as e:  # noqa: BLE001 - the vendored msg parser raises its own kinds
                raise ValueError(f"{m.topic}: its schema {m.schema_name} does not parse: {e}") from None
        dec = self._decoders[key]
        if dec is None:
            raise ValueError(f"{m.topic}: no decoder for {m.schema_name}")
        try:
            return dec(m.data)
        except Exception as e:  # noqa: BLE001 - a malformed CDR buffer raises struct/index/unicode errors
            raise ValueError(f"{m.topic}: malformed {m.schema_name} message ({type(e).__name__})") from None


def stamp_ns(header: SimpleNamespace) -> int:
    """A ``std_msgs/Header``'s stamp [ns]."""
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)
