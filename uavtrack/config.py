"""Validated access to parsed TOML tables: every failure names the file, the key and the problem.

Used by the rig loader and the simulator's scenario loader, so both report bad input the
same way: ``path: key: problem``.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from uavtrack.errors import UavtrackError
from uavtrack.frames import is_rotation


def load_toml(path: str | Path, error: type[UavtrackError]) -> dict[str, Any]:
    """Parse a TOML file; unreadable or malformed files raise ``error`` with one line."""
    p = Path(path)
    try:
        text = p.read_bytes()
    except FileNotFoundError:
        raise error(f"{p}: file not found") from None
    except OSError as e:
        raise error(f"{p}: cannot read: {e.strerror}") from None
    try:
        return tomllib.loads(text.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise error(f"{p}: not valid TOML: {e}") from None


class Table:
    """A view on one TOML table that knows its file and dotted key path for error messages."""

    def __init__(self, data: dict[str, Any], source: str, prefix: str, error: type[UavtrackError]):
        self.data = data
        self.source = source
        self.prefix = prefix
        self.error = error

    def key(self, name: str) -> str:
        return f"{self.prefix}.{name}" if self.prefix else name

    def fail(self, name: str, problem: str) -> UavtrackError:
        return self.error(f"{self.source}: {self.key(name)}: {problem}")

    def has(self, name: str) -> bool:
        return name in self.data

    def raw(self, name: str, default: Any = ...) -> Any:
        if name not in self.data:
            if default is ...:
                raise self.fail(name, "missing")
            return default
        return self.data[name]

    def table(self, name: str, default: Any = ...) -> "Table":
        v = self.raw(name, {} if default is not ... else default)
        if not isinstance(v, dict):
            raise self.fail(name, "must be a table")
        return Table(v, self.source, self.key(name), self.error)

    def tables(self, name: str, min_count: int = 0) -> list["Table"]:
        v = self.raw(name, [] if min_count == 0 else ...)
        if not isinstance(v, list) or not all(isinstance(x, dict) for x in v):
            raise self.fail(name, "must be an array of tables")
        if len(v) < min_count:
            raise self.fail(name, f"needs at least {min_count} entries, has {len(v)}")
        return [Table(x, self.source, f"{self.key(name)}[{i}]", self.error) for i, x in enumerate(v)]

    def string(self, name: str, default: Any = ...) -> str:
        v = self.raw(name, default)
        if not isinstance(v, str) or not v:
            raise self.fail(name, "must be a non-empty string")
        return v

    def number(self, name: str, default: Any = ..., *, min: float | None = None, max: float | None = None,
               positive: bool = False) -> float:
        v = self.raw(name, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.fail(name, f"must be a number, got {type(v).__name__}")
        v = float(v)
        if not math.isfinite(v):
            raise self.fail(name, "must be finite (got NaN or inf)")
        if positive and v <= 0:
            raise self.fail(name, f"must be > 0, got {v:g}")
        if min is not None and v < min:
            raise self.fail(name, f"must be >= {min:g}, got {v:g}")
        if max is not None and v > max:
            raise self.fail(name, f"must be <= {max:g}, got {v:g}")
        return v

    def integer(self, name: str, default: Any = ..., *, min: int | None = None, max: int | None = None) -> int:
        v = self.raw(name, default)
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.fail(name, f"must be an integer, got {type(v).__name__}")
        if min is not None and v < min:
            raise self.fail(name, f"must be >= {min}, got {v}")
        if max is not None and v > max:
            raise self.fail(name, f"must be <= {max}, got {v}")
        return v

    def boolean(self, name: str, default: Any = ...) -> bool:
        v = self.raw(name, default)
        if not isinstance(v, bool):
            raise self.fail(name, "must be true or false")
        return v

    def array(self, name: str, shape: tuple[int, ...], default: Any = ...) -> np.ndarray:
        v = self.raw(name, default)
        try:
            a = np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            raise self.fail(name, f"must be a numeric array of shape {shape}") from None
        if a.shape != shape:
            raise self.fail(name, f"must have shape {shape}, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise self.fail(name, "must be finite (contains NaN or inf)")
        return a

    def rotation(self, name: str) -> np.ndarray:
        R = self.array(name, (3, 3))
        if not is_rotation(R, tol=1e-6):
            err = np.abs(R.T @ R - np.eye(3)).max()
            raise self.fail(name, f"not a rotation matrix (|R^T R - I| = {err:.2g}, det = {np.linalg.det(R):.6g})")
        # remove rounding of the printed digits: nearest rotation by SVD
        U, _, Vt = np.linalg.svd(R)
        return U @ Vt

    def check_unknown(self, allowed: set[str]) -> None:
        for k in self.data:
            if k not in allowed:
                raise self.fail(k, f"unknown key (allowed: {', '.join(sorted(allowed))})")


def dump_toml(data: dict[str, Any], header: str = "") -> str:
    """TOML text of a table of the shapes rig and scenario files use (strings, booleans, numbers,
    arrays of numbers or of arrays, sub-tables, arrays of tables); ``tomllib.loads`` gives ``data``
    back (floats by ``repr``, exact). ``header``: comment lines put first."""
    lines = [f"# {h}" if h else "#" for h in header.splitlines()]

    def value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, np.integer)):
            return str(int(v))
        if isinstance(v, (float, np.floating)):
            f = float(v)
            if not math.isfinite(f):
                raise ValueError(f"TOML cannot hold {f}")
            return repr(f)
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
        if isinstance(v, np.ndarray):
            return value(v.tolist())
        if isinstance(v, (list, tuple)):
            if v and all(isinstance(x, (list, tuple, np.ndarray)) for x in v):  # a matrix: one row per line
                return "[\n" + "".join(f"  {value(x)},\n" for x in v) + "]"
            return "[" + ", ".join(value(x) for x in v) + "]"
        raise TypeError(f"cannot write {type(v).__name__} to TOML")

    def is_table(v: Any) -> bool:
        return isinstance(v, dict)

    def is_table_array(v: Any) -> bool:
        return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)

    def emit(table: dict[str, Any], path: str) -> None:
        for k, v in table.items():
            if not is_table(v) and not is_table_array(v):
                lines.append(f"{_key(k)} = {value(v)}")
        for k, v in table.items():
            sub = f"{path}.{_key(k)}" if path else _key(k)
            if is_table(v):
                lines.extend(["", f"[{sub}]"])
                emit(v, sub)
            elif is_table_array(v):
                for item in v:
                    lines.extend(["", f"[[{sub}]]"])
                    emit(item, sub)

    emit(data, "")
    return "\n".join(lines).lstrip("\n") + "\n"


def _key(k: str) -> str:
    return k if k and all(c.isalnum() or c in "_-" for c in k) else '"' + k.replace('"', '\\"') + '"'
