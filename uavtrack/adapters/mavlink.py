"""MAVLink adapter: the one place NED/FRD exist, a transport seam, and a robust codec.

Frames (docs/frames.md): the world frame is x East, y North, z Up; the body is FLU. MAVLink's
local frame is NED and its body frame FRD. Every conversion between them is a function here,
used by the bridge and by the mock autopilot alike:

    p_ned = (y, x, -z),  R_ned_frd = P R_world_body F,  P = [[0,1,0],[1,0,0],[0,0,-1]], F = diag(1,-1,-1)

so yaw_ned = pi/2 - yaw_world.

Transport seam (after httpx's ``BaseTransport``): :class:`Transport` moves datagrams;
:class:`UdpTransport` is loopback UDP that also answers any peer that wrote to it,
:func:`memory_pair` gives two connected in-process ends for socket-free tests.

Codec: :class:`MavEndpoint` wraps pymavlink's generated dialect (no ``mavutil``), parses every
datagram robustly (bad CRC, truncation, unknown ids, random bytes are counted, never raised),
applies the MAVLink 2 signing policy, and keeps a .tlog of everything in and out
(8-byte big-endian microseconds + packet, what ``mavlogdump.py`` reads).
"""

from __future__ import annotations

import hashlib
import os
import socket
import struct
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, Callable, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

Array = NDArray[np.float64]
mav = mavlink2  # message ids, enums and classes for callers

_P = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # world (ENU) <-> NED, its own inverse
_F = np.diag([1.0, -1.0, -1.0])  # FLU <-> FRD, its own inverse


# -- frame conversions (the only place NED / FRD appear) -----------------------------------------
def ned_from_world(v_world: ArrayLike) -> Array:
    """Vector(s) (..., 3) in world ENU axes -> NED axes (positions, velocities, accelerations)."""
    return np.asarray(v_world, float) @ _P.T


def world_from_ned(v_ned: ArrayLike) -> Array:
    """Vector(s) (..., 3) in NED axes -> world ENU axes."""
    return np.asarray(v_ned, float) @ _P.T


def frd_from_flu(v_flu: ArrayLike) -> Array:
    """Body vector(s) (..., 3) FLU -> FRD (angular rates, specific force)."""
    return np.asarray(v_flu, float) @ _F.T


def flu_from_frd(v_frd: ArrayLike) -> Array:
    return np.asarray(v_frd, float) @ _F.T


def R_ned_frd_from_world_body(R_world_body: ArrayLike) -> Array:
    """Attitude (3, 3) R_world_body (FLU in ENU) -> R_ned_frd."""
    return _P @ np.asarray(R_world_body, float) @ _F


def R_world_body_from_ned_frd(R_ned_frd: ArrayLike) -> Array:
    return _P @ np.asarray(R_ned_frd, float) @ _F


def yaw_ned_from_world(yaw_world: float) -> float:
    """Heading [rad]: world yaw (from x East, counter-clockwise) -> NED yaw (from North, clockwise), in (-pi, pi]."""
    return float(np.arctan2(np.cos(yaw_world), np.sin(yaw_world)))


def yaw_world_from_ned(yaw_ned: float) -> float:
    return float(np.arctan2(np.cos(yaw_ned), np.sin(yaw_ned)))


def cov_ned_from_world(cov_world: ArrayLike) -> Array:
    """Covariance (3, 3) of a world vector -> NED."""
    c = np.asarray(cov_world, float)
    return _P @ c @ _P.T


def urt21(cov: ArrayLike) -> list[float]:
    """Upper-right triangle (21 values, row-major) of a 6x6 covariance, MAVLink's layout."""
    c = np.asarray(cov, float)
    return [float(c[i, j]) for i in range(6) for j in range(i, 6)]


# -- transport -----------------------------------------------------------------------------------
class Transport(Protocol):
    def send(self, data: bytes) -> None: ...
    def recv(self, timeout: float = 0.0) -> list[bytes]: ...
    def close(self) -> None: ...


def parse_endpoint(text: str) -> tuple[str, int]:
    """``host:port`` or ``udpout:host:port`` / ``udp:host:port`` -> (host, port); ValueError otherwise."""
    parts = text.split(":")
    if parts[0] in ("udpout", "udp", "udpin"):
        parts = parts[1:]
    if len(parts) != 2 or not parts[1].isdigit() or not 0 < int(parts[1]) < 65536:
        raise ValueError(f"bad MAVLink endpoint {text!r} (expected [udpout:]HOST:PORT)")
    return parts[0] or "127.0.0.1", int(parts[1])


class UdpTransport:
    """UDP on ``bind`` (loopback by default; port 0 picks one), sending to fixed ``peers`` and to
    every address that has sent us a datagram (how PX4 SITL answers an offboard client)."""

    def __init__(self, bind: tuple[str, int] = ("127.0.0.1", 0), peers: list[tuple[str, int]] | None = None,
                 learn_peers: bool = True):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(bind)
        self.peers: list[tuple[str, int]] = list(peers or [])
        self.learn_peers = learn_peers
        self.counts: Counter[str] = Counter()

    @property
    def address(self) -> tuple[str, int]:
        return self.sock.getsockname()

    def send(self, data: bytes) -> None:
        for p in self.peers:
            try:
                self.sock.sendto(data, p)
            except OSError:  # nobody listening (ICMP unreachable) or a transient error
                self.counts["send_error"] += 1

    def recv(self, timeout: float = 0.0) -> list[bytes]:
        out = []
        self.sock.settimeout(timeout if timeout > 0 else 0.0)
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, socket.timeout):
                break
            except OSError:
                self.counts["recv_error"] += 1
                break
            if self.learn_peers and addr not in self.peers:
                self.peers.append(addr)
            out.append(data)
            self.sock.settimeout(0.0)
        return out

    def close(self) -> None:
        self.sock.close()


class _MemoryEnd:
    def __init__(self, inbox: deque[bytes], outbox: deque[bytes], cond: threading.Condition):
        self.inbox, self.outbox, self.cond = inbox, outbox, cond
        self.closed = False

    def send(self, data: bytes) -> None:
        with self.cond:
            self.outbox.append(bytes(data))
            self.cond.notify_all()

    def recv(self, timeout: float = 0.0) -> list[bytes]:
        with self.cond:
            if not self.inbox and timeout > 0:
                self.cond.wait(timeout)
            out = list(self.inbox)
            self.inbox.clear()
        return out

    def close(self) -> None:
        self.closed = True


def memory_pair(maxlen: int | None = None) -> tuple[_MemoryEnd, _MemoryEnd]:
    """Two connected in-memory transports (what one sends, the other receives). ``maxlen``: each
    end holds at most that many unread packets, dropping the oldest (as a full socket buffer
    drops; for a sink nobody reads)."""
    a, b = deque(maxlen=maxlen), deque(maxlen=maxlen)
    cond = threading.Condition()
    return _MemoryEnd(a, b, cond), _MemoryEnd(b, a, cond)


# -- codec ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SigningConfig:
    """MAVLink 2 signing: ``key`` (32 bytes); ``permissive`` accepts unsigned packets (counted),
    for clients that cannot sign (MAVSDK 4.x). Wrongly signed packets are always rejected."""

    key: bytes
    permissive: bool = False
    link_id: int = 0


def signing_key_from_passphrase(passphrase: str) -> bytes:
    """The 32-byte key MAVProxy's ``signing setup PASSPHRASE`` derives (SHA-256 of the passphrase)."""
    return hashlib.sha256(passphrase.encode()).digest()


SIGNING_EPOCH_UNIX = 1420070400  # 2015-01-01 00:00:00 UTC
SIGNING_NEW_STREAM_WINDOW = 6000 * 1000  # a new stream may be this far behind us (1 min in 10 us units)


def signing_timestamp_now() -> int:
    """MAVLink 2 signing timestamp from the wall clock: 10 us units since 2015-01-01 UTC (never < 0)."""
    return max(int((time.time() - SIGNING_EPOCH_UNIX) * 1e5), 0)


def resolve_endpoint(host: str, port: int) -> tuple[str, int]:
    """The IPv4 address of ``host`` (resolved once, at start); ValueError naming it when it does not resolve."""
    try:
        infos = socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
    except (socket.gaierror, UnicodeError) as e:
        raise ValueError(f"cannot resolve host {host!r}: {getattr(e, 'strerror', None) or e}") from None
    return infos[0][4][0], port


def _split_frames(data: bytes) -> list[bytes]:
    """Split a datagram into MAVLink frames by their length fields; an unparseable tail stays one piece."""
    out, i = [], 0
    while i < len(data):
        if data[i] == 0xFD and i + 3 <= len(data):
            n = 12 + data[i + 1] + (13 if data[i + 2] & 0x01 else 0)
        elif data[i] == 0xFE and i + 2 <= len(data):
            n = 8 + data[i + 1]
        else:
            out.append(data[i:])
            break
        out.append(data[i:i + n])
        i += n
    return out


class MavEndpoint:
    """Encode/decode MAVLink 2 over a :class:`Transport` as system/component ``sysid/compid``.

    :meth:`poll` returns decoded messages; everything unusable is counted in ``counts``
    (``bad_data``, ``bad_crc``, ``unknown_id``, ``unsigned_rejected``, ``bad_signature`` ...).
    ``tlog`` (a path) records every packet in and out with a wall or simulated timestamp.
    """

    def __init__(self, transport: Transport, sysid: int, compid: int, signing: SigningConfig | None = None,
                 tlog: str | Path | None = None, clock: Callable[[], float] | None = None):
        self.transport = transport
        self.mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.counts: Counter[str] = Counter()
        self.clock = clock or time.time
        # .tlog stamps are Unix epoch microseconds (what mavlogdump.py and MAVProxy expect): a
        # simulated or log clock is carried onto the wall clock at which the endpoint started
        self._tlog_offset = time.time() - self.clock()
        self._tlog: BinaryIO | None = open(tlog, "wb") if tlog else None
        # tap(direction, packet bytes, decoded messages): lets a caller log the traffic (e.g. into MCAP)
        self.tap: Callable[[str, bytes, list[Any]], None] | None = None
        self._frame_signed = False
        self._lock = threading.Lock()
        self.signing = signing
        if signing is not None:
            s = self.mav.signing
            s.secret_key = signing.key
            s.sign_outgoing = True
            s.link_id = signing.link_id
            s.timestamp = signing_timestamp_now()  # the wall clock, whatever clock the endpoint runs on
            s.allow_unsigned_callback = self._allow_unsigned
            self.mav.check_signature = self._check_signature  # pymavlink's stores the stamp before checking

    def _allow_unsigned(self, _mav: Any, msg_id: int) -> bool:
        if self._frame_signed:  # the signature was wrong: never accepted
            self.counts["bad_signature"] += 1
            return False
        if self.signing is not None and self.signing.permissive:
            self.counts["unsigned_accepted"] += 1
            return True
        self.counts["unsigned_rejected"] += 1
        return False

    def _check_signature(self, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        """MAVLink 2 signature check with the stream timestamp advanced only by a packet whose
        signature verifies (pymavlink records the timestamp first, so one forged packet with a
        huge timestamp would lock the real sender out for ever)."""
        s = self.mav.signing
        assert s.secret_key is not None
        tlow, thigh = struct.unpack("<IH", bytes(msgbuf[-12:-6]))
        timestamp = tlow + (thigh << 32)
        if hashlib.sha256(bytes(s.secret_key) + bytes(msgbuf[:-6])).digest()[:6] != bytes(msgbuf[-6:]):
            return False
        stream = (msgbuf[-13], src_system, src_component)
        last = s.stream_timestamps.get(stream)
        if last is not None and timestamp <= last:
            self.counts["replayed_signature"] += 1  # an old (replayed) packet
            return False
        if last is None and timestamp + SIGNING_NEW_STREAM_WINDOW < s.timestamp:
            self.counts["stale_stream"] += 1
            return False
        s.stream_timestamps[stream] = timestamp
        s.timestamp = max(s.timestamp, timestamp)
        return True

    def _reset_parser(self) -> None:
        m = self.mav
        m.buf = bytearray()
        m.buf_index = 0
        m.expected_length = mavlink2.HEADER_LEN_V1 + 2
        m.have_prefix_error = False

    def _log(self, data: bytes) -> None:
        if self._tlog is not None:
            self._tlog.write(struct.pack(">Q", max(int((self.clock() + self._tlog_offset) * 1e6), 0)) + data)

    def flush(self) -> None:
        """Write what the .tlog holds to disk (a long-running server calls it on a signal)."""
        if self._tlog is not None:
            self._tlog.flush()

    def send(self, msg: Any) -> bytes:
        with self._lock:  # a streaming thread may send too: sequence numbers and signing stay ordered
            if self.signing is not None:  # monotonic per link, and never behind the wall clock
                self.mav.signing.timestamp = max(self.mav.signing.timestamp, signing_timestamp_now())
            data = msg.pack(self.mav)
            self.transport.send(data)
            self._log(data)
            if self.tap is not None:
                self.tap("out", data, [msg])
        self.counts["sent"] += 1
        return data

    def decode(self, data: bytes) -> list[Any]:
        """Decode one datagram into messages (bad frames counted, never raised)."""
        out = []
        for frame in _split_frames(data):
            self._frame_signed = len(frame) > 2 and frame[0] == 0xFD and bool(frame[2] & 0x01)
            try:
                msgs = self.mav.parse_buffer(frame) or []
            except Exception:  # pymavlink raises a few non-MAVError types on garbage
                self.counts["bad_data"] += 1
                msgs = []
            if self.mav.buf_len() > 0:  # a datagram never continues in the next one: drop the tail
                self.counts["truncated"] += 1
                self._reset_parser()
            for m in msgs:
                if m.get_type().startswith("UNKNOWN_"):  # robust parsing yields ids outside the dialect so
                    self.counts["unknown_id"] += 1
                elif m.get_type() == "BAD_DATA":
                    reason = getattr(m, "reason", "")
                    key = ("bad_crc" if "CRC" in reason else "unknown_id" if "unknown MAVLink message ID" in reason
                           else "rejected_signature" if "signature" in reason else "bad_data")
                    self.counts[key] += 1
                else:
                    out.append(m)
        if out:
            self._log(data)
            if self.tap is not None:
                self.tap("in", data, out)
        self.counts["received"] += len(out)
        return out

    def poll(self, timeout: float = 0.0) -> list[Any]:
        out = []
        for d in self.transport.recv(timeout):
            out += self.decode(d)
        return out

    def close(self) -> None:
        if self._tlog is not None:
            self._tlog.close()
            self._tlog = None
        self.transport.close()
