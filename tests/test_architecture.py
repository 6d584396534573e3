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
