"""The commands against signals, damaged files, bad names and closed pipes (issue: reliability).
Subprocesses throughout: what a user's shell sees (exit codes, one line, no traceback)."""

from __future__ import annotations

import os
import shutil
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

from uavtrack.adapters.mcaplog import ReadReport, is_complete, read_messages, read_messages_fast, read_metadata
from uavtrack.cli import main
from uavtrack.logformat import topics as tp

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "uavtrack.cli"]


def start(*args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([*CLI, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=kw.get("cwd"), start_new_session=True)


def wait_for(pred, timeout: float, step: float = 0.1) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step)
    return False


def children(pid: int) -> set[int]:
    """Every descendant of ``pid`` (Linux /proc)."""
    kids: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            kids.setdefault(ppid, []).append(int(d.name))
    out, todo = set(), [pid]
    while todo:
        for c in kids.get(todo.pop(), []):
            if c not in out:
                out.add(c)
                todo.append(c)
    return out


def alive(pid: int) -> bool:
    try:
        st = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return st.rsplit(")", 1)[1].split()[0] != "Z"


def finish(p: subprocess.Popen, timeout: float = 60) -> tuple[int, str, str]:
    out, err = p.communicate(timeout=timeout)
    return p.returncode, out, err


@pytest.mark.parametrize("sig,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_replay_one_signal_finishes_the_output_two_stop_at_once(cruise_log: Path, tmp_path: Path, sig, code) -> None:
    for n in (1, 2):
        out = tmp_path / f"o{n}.mcap"
        p = start("replay", str(cruise_log), "--out", str(out), "--rate", "0.5")
        assert wait_for(lambda: out.with_name(out.name + ".part").exists(), 60)
        time.sleep(1.5)
        for _ in range(n):
            p.send_signal(sig)
            time.sleep(0.05)
        rc, _, err = finish(p)
        assert rc == code and "Traceback" not in err, err
        # valid and marked interrupted (a second signal may leave no file, never a half one)
        if n == 1 or out.exists():
            assert is_complete(out) and read_metadata(out)[tp.META_REPLAY]["interrupted"] == "True"
        assert not out.with_name(out.name + ".part").exists()


def test_sigkill_of_the_daemon_takes_its_workers_with_it(cruise_log: Path, tmp_path: Path) -> None:
    src, dst = tmp_path / "in", tmp_path / "out"
    src.mkdir()
    shutil.copy(cruise_log, src / "c.mcap")
    p = start("replay", "--watch", str(src), "--out-dir", str(dst), "--rate", "0.25")
    try:
        assert wait_for(lambda: len(children(p.pid)) >= 2, 60), "no workers started"
        time.sleep(1.0)
        kids = children(p.pid)
        os.kill(p.pid, signal.SIGKILL)
        p.wait(10)
        assert wait_for(lambda: not any(alive(k) for k in kids), 10), [k for k in kids if alive(k)]
    finally:
        for k in children(p.pid):
            try:
                os.kill(k, signal.SIGKILL)
            except OSError:
                pass


def test_watch_stops_cleanly_on_sigterm(cruise_log: Path, tmp_path: Path) -> None:
    src, dst = tmp_path / "in", tmp_path / "out"
    src.mkdir()
    p = start("replay", "--watch", str(src), "--out-dir", str(dst))
    assert wait_for(dst.exists, 60)  # made once the handlers are in place
    time.sleep(1.5)
    p.send_signal(signal.SIGTERM)
    rc, out, err = finish(p, 30)
    assert rc == 143 and "Traceback" not in err and "watching" in out


def test_a_host_that_does_not_resolve_is_one_line(cruise_log: Path, tmp_path: Path) -> None:
    r = subprocess.run([*CLI, "replay", str(cruise_log), "--out", str(tmp_path / "o.mcap"), "--mavlink",
                        "udpout:no.such.host.invalid:14540"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "cannot resolve host 'no.such.host.invalid'" in r.stderr
    assert r.stderr.count("\n") == 1 and not (tmp_path / "o.mcap").exists()


def _flip(src: Path, dst: Path, at: float, n: int = 3) -> None:
    shutil.copy(src, dst)
    size = dst.stat().st_size
    with open(dst, "r+b") as f:
        for k in range(n):
            f.seek(int(size * at) + 997 * k)
            b = f.read(1)
            f.seek(-1, os.SEEK_CUR)
            f.write(bytes([b[0] ^ 0x10]))


def test_one_damaged_chunk_costs_only_its_own_time(cruise_log: Path, tmp_path: Path) -> None:
    bad = tmp_path / "bad.mcap"
    _flip(cruise_log, bad, 0.3)
    n_all = sum(1 for _ in read_messages(cruise_log))
    for reader in (read_messages, lambda p, t, r: read_messages_fast(p, t, r)):
        rep = ReadReport()
        n = sum(1 for _ in reader(bad, None, rep))
        assert not rep.complete and rep.lost_ns and 0.5 * n_all < n < n_all
        assert rep.lost_s < 2.0  # one chunk's worth, not the rest of the log
    out = tmp_path / "o.mcap"
    r = subprocess.run([*CLI, "replay", str(bad), "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and "partial" in r.stdout and "lost log time" in r.stdout, r.stdout + r.stderr
    meta = read_metadata(out)[tp.META_REPLAY]
    assert meta["partial"] == "True" and meta["interrupted"] == "False" and meta["lost_ranges_s"]
    assert int(meta["frame_sets"]) > 60  # the sets after the damage are there (4 s log: ~120)


def test_a_chunk_whose_length_is_damaged_is_resynchronised(cruise_log: Path, tmp_path: Path) -> None:
    """A flipped bit in a chunk's length field: the forward reader finds the next chunk."""
    bad = tmp_path / "len.mcap"
    shutil.copy(cruise_log, bad)
    data = bytearray(bad.read_bytes())
    first = data.index(b"\x06", 8)  # the header record comes first; find chunk records after it
    chunks = []
    pos = 8
    while pos + 9 < len(data) and len(chunks) < 6:
        op, ln = data[pos], struct.unpack_from("<Q", data, pos + 1)[0]
        if op == 0x06:
            chunks.append(pos)
        pos += 9 + ln
    assert first and len(chunks) >= 4
    struct.pack_into("<Q", data, chunks[2] + 1, 2**40)  # an absurd length
    bad.write_bytes(bytes(data[:-8]) + b"\x00" * 8)  # no footer: the forward scan reads it
    rep = ReadReport()
    n = sum(1 for _ in read_messages(bad, None, rep))
    assert not rep.complete and n > 0.5 * sum(1 for _ in read_messages(cruise_log))


def test_tlog_stamps_are_unix_epoch_microseconds(cruise_log: Path, tmp_path: Path) -> None:
    out = tmp_path / "o.mcap"
    assert main(["replay", str(cruise_log), "--out", str(out)]) == 0
    raw = out.with_suffix(".tlog").read_bytes()
    t_us = struct.unpack(">Q", raw[:8])[0]
    assert abs(t_us * 1e-6 - time.time()) < 3600  # mavlogdump shows today, not 1970


def test_autopilot_stops_cleanly_on_sigterm_with_its_tlog(tmp_path: Path) -> None:
    tlog = tmp_path / "ap.tlog"
    p = start("sim", "autopilot", "--bind", "127.0.0.1:14791", "--send", "127.0.0.1:14792", "--tlog", str(tlog),
              "--signing-key", "k")
    assert wait_for(tlog.exists, 60)  # opened just before the handlers go in
    time.sleep(1.5)
    p.send_signal(signal.SIGTERM)
    rc, out, err = finish(p, 20)
    assert rc == 143 and "Traceback" not in err and "stopped at t=" in out, err
    raw = tlog.read_bytes()
    assert len(raw) > 200 and raw[8] == 0xFD  # whole records, signed MAVLink 2


def test_record_and_fly_finish_their_logs_on_a_signal(tmp_path: Path) -> None:
    rec, fly = tmp_path / "r.mcap", tmp_path / "f.mcap"
    for args, out in ((["sim", "record", "--scenario", "cruise", "--duration", "20", "--out", str(rec)], rec),
                      (["fly", "--scenario", "landing", "--duration", "20", "--out", str(fly)], fly)):
        p = start(*args)
        assert wait_for(lambda: out.with_name(out.name + ".part").exists(), 60)
        time.sleep(4.0)
        p.send_signal(signal.SIGINT)
        rc, _, err = finish(p, 60)
        assert rc == 130 and "Traceback" not in err, err
        assert is_complete(out) and not out.with_name(out.name + ".part").exists()
        meta = read_metadata(out)
        assert (meta.get(tp.META_RECORD) or meta.get(tp.META_FLIGHT))["interrupted"] == "True"


def test_demo_stops_on_a_signal(tmp_path: Path) -> None:
    p = start("demo", "--out-dir", str(tmp_path / "demo"), "--duration", "20")
    assert wait_for(lambda: list((tmp_path / "demo").glob("*.part")), 60)
    time.sleep(3.0)
    p.send_signal(signal.SIGTERM)
    rc, out, err = finish(p, 60)
    assert rc == 143 and "Traceback" not in err and "stopped:" in out, err


@pytest.mark.parametrize("bound,needle", [
    ("fused.all.pos_rmse_m=nan", "finite"), ("rig.all.pos_rmse_m=inf", "finite"), ("=1", "finite")])
def test_fail_above_rejects_non_finite_bounds(run_log: Path, capsys, bound: str, needle: str) -> None:
    assert main(["report", str(run_log), "--fail-above", bound]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0]


def test_fail_above_tells_a_typo_from_a_missing_source_and_reaches_every_number(run_log: Path, capsys) -> None:
    rc = main(["report", str(run_log), "--fail-above", "fused.all.pos_rmse_mm=1", "--fail-above",
               "fused.all.ate.rmse=1e-12", "--fail-above", "sources.rig.phases.all.ate.max=1e-12",
               "--fail-above", "rig.all.pos_rmse_m=100"])
    out = capsys.readouterr().out
    assert rc == 1
    assert "fused.all.pos_rmse_mm: unknown metric (nearest: fused.all.pos_rmse_m" in out
    assert "fused.all.ate.rmse = " in out and "sources.rig.phases.all.ate.max = " in out
    assert "rig.all.pos_rmse_m" not in out.split("over their bounds")[1]  # within its bound


def test_a_closed_pipe_ends_quietly() -> None:
    r = subprocess.run(f"{sys.executable} -m uavtrack.cli rig check {ROOT / 'rigs' / 'lab.toml'} | head -1",
                       shell=True, capture_output=True, text=True, timeout=120)
    assert r.stdout.count("\n") == 1 and "Traceback" not in r.stderr and "BrokenPipe" not in r.stderr, r.stderr


def test_wrong_payloads_are_counted_not_fatal(cruise_log: Path, tmp_path: Path) -> None:
    """IMU samples that are not JSON, an image message that carries another schema's bytes: the
    replay counts them and goes on."""
    from uavtrack.adapters.mcaplog import McapLogWriter, read_attachments
    from uavtrack.replay import ReplayOptions, replay

    bad = tmp_path / "payloads.mcap"
    w = McapLogWriter(bad)
    for name, d in read_attachments(cruise_log).items():
        w.attach(name, d, "application/toml")
    k_imu = k_img = 0
    for m in read_messages(cruise_log):
        if m.topic == tp.IMU:
            k_imu += 1
            if k_imu % 10 == 0:
                m = type(m)(m.topic, m.schema_name, m.encoding, m.log_time_ns, b"\x00not json{", m.schema_encoding,
                            m.schema_data)
        elif tp.camera_of_image_topic(m.topic) == "ext1":
            k_img += 1
            if k_img == 40:
                m = type(m)(m.topic, m.schema_name, m.encoding, m.log_time_ns, b'{"angular_velocity": 1}',
                            m.schema_encoding, m.schema_data)
        w.write_copy(m)
    w.close()
    r = replay(bad, tmp_path / "o.mcap", ReplayOptions(progress=False))
    assert r.counts["imu_bad"] == k_imu // 10 and r.counts.get("corrupt_frames", 0) >= 1
    assert r.frame_sets > 100 and not r.interrupted
