"""Layering rules: core is pure math, uavtrack never imports sim."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
IO_MODULES = {"cv2", "mcap", "mcap_protobuf", "pymavlink", "gtsam", "socket", "os", "pathlib", "time", "io",
              "json", "subprocess", "threading", "multiprocessing", "asyncio", "tqdm", "matplotlib"}


def imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module.split(".")[0])
    return out


def test_uavtrack_never_imports_sim():
    for p in (ROOT / "uavtrack").rglob("*.py"):
        assert "sim" not in imports(p), p


def test_core_is_pure_math():
    # detect.py uses OpenCV image primitives (colour conversion, inRange, labelling) on arrays only
    allowed = {"detect.py": {"cv2"}}
    for p in (ROOT / "uavtrack" / "core").glob("*.py"):
        bad = (imports(p) & IO_MODULES) - allowed.get(p.name, set())
        assert not bad, f"{p.name} imports {bad}"


TOPIC_PREFIXES = ("/cam/", "/imu", "/truth", "/tf", "/estimate", "/control", "/timing", "/events", "/mavlink")
# the log format's owner, and the contract test that pins its names to docs/log-format.md
TOPIC_OWNERS = {ROOT / "uavtrack" / "logformat" / "topics.py", ROOT / "tests" / "test_logformat.py",
                Path(__file__).resolve()}


def topic_literals(path: Path) -> list[tuple[int, str]]:
    """String constants (and the literal parts of f-strings) that start like a topic name."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and node.value.startswith(TOPIC_PREFIXES):
            out.append((node.lineno, node.value))
    return out


def test_no_topic_is_spelt_outside_the_log_format_module():
    found = []
    for top in ("uavtrack", "sim", "benchmarks", "tests"):
        for p in (ROOT / top).rglob("*.py"):
            if p.resolve() not in TOPIC_OWNERS:
                found += [f"{p.relative_to(ROOT)}:{n}: {s!r}" for n, s in topic_literals(p)]
    assert not found, "topic names belong in uavtrack/logformat/topics.py:\n" + "\n".join(found)
