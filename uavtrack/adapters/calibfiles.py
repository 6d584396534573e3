"""Camera calibration files people keep: OpenCV FileStorage YAML, ROS ``camera_info`` YAML, Kalibr camchains.

Reading gives :class:`CalibratedCamera` records (a name, a :class:`CameraModel`, and the camera's
pose when the file holds one); writing takes the cameras of a rig. The formats:

- **OpenCV FileStorage** (``cv2.FileStorage``, as OpenCV's calibration samples write it):
  ``image_width``, ``image_height``, ``camera_matrix`` and ``distortion_coefficients`` as
  ``!!opencv-matrix``; optional ``camera_name`` and ``distortion_model`` (a ROS model name; without
  it 4, 5 or 8 coefficients are plumb_bob / rational_polynomial; ``fisheye=True`` reads a 4-term
  ``cv2.fisheye`` file). uavtrack also writes (and reads) ``T_world_cam`` / ``T_body_cam``, 4x4.
- **ROS camera_info YAML** (``camera_calibration_parsers``): ``image_width``, ``image_height``,
  ``camera_name``, ``camera_matrix``, ``distortion_model``, ``distortion_coefficients``,
  ``rectification_matrix``, ``projection_matrix`` (``rows``, ``cols``, ``data``). No extrinsics:
  in ROS those come from TF.
- **Kalibr camchain** (``camchain.yaml``): ``cam0``, ``cam1``... with ``camera_model: pinhole``,
  ``intrinsics: [fu, fv, pu, pv]``, ``distortion_model: radtan | equidistant | none``,
  ``distortion_coeffs``, ``resolution: [w, h]``, and for ``camN`` (N > 0) ``T_cn_cnm1``, the
  transform from camera N-1's frame to camera N's (``p_cn = T_cn_cnm1 p_cnm1``).

Every failure is one line (:class:`RigError`) naming the file and what was found.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from uavtrack.core.camera import DISTORTION_MODELS, CameraModel
from uavtrack.errors import RigError
from uavtrack.frames import invert_T, is_rotation
from uavtrack.logformat import topics as tp

Array = NDArray[np.float64]
FORMATS = ("opencv", "ros", "kalibr")


@dataclass(frozen=True)
class CalibratedCamera:
    """One camera from a calibration file. ``T_ref_cam`` (4, 4): its pose in ``ref`` when the file
    gives one (``ref``: "world", "body", or for a Kalibr chain "cam0", the chain's first camera);
    None when it does not (OpenCV and ROS intrinsics files)."""

    name: str
    model: CameraModel
    T_ref_cam: Array | None = None
    ref: str = "world"
    topic: str = ""  # a Kalibr camera's ``rostopic``


def detect_format(path: Path, text: str) -> str:
    """Which of :data:`FORMATS` a file is, by its content; RigError naming what it found otherwise."""
    head = text.lstrip()[:200]
    if head.startswith("%YAML:1.0") or "!!opencv-matrix" in text:
        return "opencv"
    data = _yaml(path, text)
    if isinstance(data, dict):
        if "camera_matrix" in data and isinstance(data["camera_matrix"], dict):
            return "ros"
        if any(isinstance(v, dict) and "intrinsics" in v for v in data.values()):
            return "kalibr"
        keys = ", ".join(sorted(map(str, data))[:8])
        raise RigError(f"{path}: not a calibration format uavtrack knows (OpenCV FileStorage, ROS camera_info, "
                       f"Kalibr camchain): found a YAML mapping with keys {keys}")
    raise RigError(f"{path}: not a calibration format uavtrack knows: found {type(data).__name__}, not a YAML mapping")


def read_calibration(path: str | Path, fisheye: bool = False) -> list[CalibratedCamera]:
    """Every camera in one calibration file (format detected from its content)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise RigError(f"{p}: file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise RigError(f"{p}: cannot read: {e}") from None
    fmt = detect_format(p, text)
    try:
        if fmt == "opencv":
            return [_read_opencv(p, fisheye)]
        if fmt == "ros":
            return [_read_ros(p, _yaml(p, text))]
        return _read_kalibr(p, _yaml(p, text))
    except (KeyError, TypeError, ValueError, IndexError) as e:
        raise RigError(f"{p}: {fmt} calibration: {_what(e)}") from None


def _what(e: Exception) -> str:
    return f"missing {e}" if isinstance(e, KeyError) else str(e)


def _yaml(path: Path, text: str) -> Any:
    import yaml

    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise RigError(f"{path}: not valid YAML: {str(e).splitlines()[0]}") from None


def _model(width: Any, height: Any, K: Array, dist: Array, dmodel: str, P: Array | None = None) -> CameraModel:
    w, h = int(width), int(height)
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise ValueError(f"image size {w}x{h} out of range")
    if K.shape != (3, 3):
        raise ValueError(f"camera matrix of shape {K.shape}, not 3x3")
    return CameraModel.from_ros(w, h, dmodel, dist, K.ravel(), None if P is None else P.ravel())


def _pose(T: Any, what: str) -> Array:
    A = np.asarray(T, dtype=float)
    # printed rotations are rounded (4 decimals in hand-kept files): checked to 1e-3, then orthonormalised
    if A.shape != (4, 4) or not np.allclose(A[3], [0, 0, 0, 1]) or not is_rotation(A[:3, :3], tol=1e-3):
        raise ValueError(f"{what} is not a 4x4 rigid transform")
    U, _, Vt = np.linalg.svd(A[:3, :3])
    A = A.copy()
    A[:3, :3] = U @ Vt
    return A


def _model_for_count(n: int, fisheye: bool) -> str:
    if fisheye:
        if n != 4:
            raise ValueError(f"a fisheye file has 4 distortion coefficients, not {n}")
        return "equidistant"
    if n in (4, 5):
        return "plumb_bob"
    if n == 8:
        return "rational_polynomial"
    raise ValueError(f"{n} distortion coefficients: uavtrack supports 4/5 (plumb_bob), 8 (rational_polynomial) "
                     f"and the 4-term fisheye (equidistant)")


# -- OpenCV FileStorage (through cv2, which defines the format) ---------------------------------
def _read_opencv(p: Path, fisheye: bool) -> CalibratedCamera:
    import cv2

    try:
        fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    except cv2.error as e:
        raise ValueError(f"cv2.FileStorage cannot parse it ({str(e).strip().splitlines()[-1]})") from None
    try:
        def node(name: str) -> Any:
            n = fs.getNode(name)
            return None if n.empty() else n

        K, D = node("camera_matrix"), node("distortion_coefficients")
        if K is None or D is None:
            raise KeyError("camera_matrix or distortion_coefficients")
        Km, Dm = K.mat(), D.mat()
        if Km is None or Dm is None:
            raise ValueError("camera_matrix / distortion_coefficients are not matrices")
        w, h = node("image_width"), node("image_height")
        if w is None or h is None:
            raise KeyError("image_width or image_height")
        name_n, model_n = node("camera_name"), node("distortion_model")
        dist = np.asarray(Dm, float).ravel()
        dmodel = model_n.string() if model_n is not None else _model_for_count(dist.size, fisheye)
        if dmodel not in DISTORTION_MODELS:
            raise ValueError(f"distortion_model {dmodel!r} (known: {', '.join(DISTORTION_MODELS)})")
        model = _model(w.real(), h.real(), np.asarray(Km, float), dist, dmodel)
        T, ref = None, "world"
        for key, r in (("T_world_cam", "world"), ("T_body_cam", "body")):
            n = node(key)
            if n is not None:
                T, ref = _pose(n.mat(), key), r
        name = name_n.string() if name_n is not None and name_n.string() else p.stem
        return CalibratedCamera(name, model, T, ref)
    finally:
        fs.release()


def write_opencv(path: str | Path, name: str, model: CameraModel, T_ref_cam: Array | None = None,
                 ref: str = "world") -> None:
    """One camera as OpenCV FileStorage YAML (``cv2.FileStorage``), with its pose when given."""
    import cv2

    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    try:
        fs.write("camera_name", name)
        fs.write("image_width", int(model.width))
        fs.write("image_height", int(model.height))
        fs.write("camera_matrix", np.asarray(model.K, np.float64))
        fs.write("distortion_model", model.distortion_model)
        fs.write("distortion_coefficients", np.asarray(model.dist, np.float64).reshape(1, -1))
        if T_ref_cam is not None:
            fs.write(f"T_{ref}_cam", np.asarray(T_ref_cam, np.float64))
    finally:
        fs.release()


# -- ROS camera_info YAML -----------------------------------------------------------------------
def _ros_matrix(data: dict, key: str, shape: tuple[int, int] | None) -> Array:
    m = data[key]
    a = np.asarray(m["data"], dtype=float)
    if shape is not None:
        if a.size != shape[0] * shape[1]:
            raise ValueError(f"{key} has {a.size} values, not {shape[0] * shape[1]}")
        a = a.reshape(shape)
    return a


def _read_ros(p: Path, data: dict) -> CalibratedCamera:
    K = _ros_matrix(data, "camera_matrix", (3, 3))
    D = _ros_matrix(data, "distortion_coefficients", None).ravel()
    P = _ros_matrix(data, "projection_matrix", (3, 4)) if "projection_matrix" in data else None
    dmodel = str(data.get("distortion_model", "plumb_bob"))
    if dmodel not in DISTORTION_MODELS:
        raise ValueError(f"distortion_model {dmodel!r} (known: {', '.join(DISTORTION_MODELS)})")
    model = _model(data["image_width"], data["image_height"], K, D, dmodel, P)
    return CalibratedCamera(str(data.get("camera_name") or p.stem), model)


def ros_camera_info_dict(name: str, model: CameraModel) -> dict[str, Any]:
    """The camera_info YAML mapping of an unrectified camera (R = I, P = [K | 0])."""
    def mat(a: Array, rows: int, cols: int) -> dict[str, Any]:
        return {"rows": rows, "cols": cols, "data": [float(x) for x in np.asarray(a).ravel()]}

    return {"image_width": int(model.width), "image_height": int(model.height), "camera_name": name,
            "camera_matrix": mat(model.K, 3, 3), "distortion_model": model.distortion_model,
            "distortion_coefficients": mat(model.dist, 1, model.dist.size),
            "rectification_matrix": mat(np.eye(3), 3, 3),
            "projection_matrix": mat(np.hstack([model.K, np.zeros((3, 1))]), 3, 4)}


def write_ros(path: str | Path, name: str, model: CameraModel) -> None:
    import yaml

    Path(path).write_text(yaml.safe_dump(ros_camera_info_dict(name, model), sort_keys=False), encoding="utf-8")


# -- Kalibr camchain ----------------------------------------------------------------------------
_KALIBR_DIST = {"radtan": "plumb_bob", "equidistant": "equidistant", "none": "plumb_bob"}


def _read_kalibr(p: Path, data: dict) -> list[CalibratedCamera]:
    keys = sorted((k for k, v in data.items() if isinstance(v, dict) and "intrinsics" in v),
                  key=lambda k: (len(str(k)), str(k)))
    out: list[CalibratedCamera] = []
    T_cam0_prev = np.eye(4)
    for i, k in enumerate(keys):
        c = data[k]
        proj = str(c.get("camera_model", "pinhole"))
        if proj != "pinhole":
            raise ValueError(f"{k}: camera_model {proj!r} (uavtrack reads pinhole cameras)")
        dk = str(c.get("distortion_model", "none"))
        if dk not in _KALIBR_DIST:
            raise ValueError(f"{k}: distortion_model {dk!r} (uavtrack reads {', '.join(_KALIBR_DIST)})")
        fu, fv, pu, pv = (float(x) for x in c["intrinsics"])
        w, h = c["resolution"]
        dist = np.asarray(c.get("distortion_coeffs", []), dtype=float)
        if dk == "none":
            dist = np.zeros(5)
        model = _model(w, h, np.array([[fu, 0, pu], [0, fv, pv], [0, 0, 1]]), dist, _KALIBR_DIST[dk])
        if i > 0:
            if "T_cn_cnm1" not in c:
                raise KeyError(f"{k}.T_cn_cnm1")
            T_cam0_prev = T_cam0_prev @ invert_T(_pose(c["T_cn_cnm1"], f"{k}.T_cn_cnm1"))
        out.append(CalibratedCamera(str(k), model, T_cam0_prev.copy(), "cam0", str(c.get("rostopic", ""))))
    if not out:
        raise ValueError("no cameras")
    return out


def kalibr_camchain_dict(cams: list[tuple[str, CameraModel, Array]]) -> dict[str, Any]:
    """A camchain of (name, model, T_world_cam) in order: cam0, cam1... with ``T_cn_cnm1``; the names
    go into ``rostopic`` (``/NAME/image_raw``). Rational-polynomial cameras have no Kalibr form."""
    out: dict[str, Any] = {}
    prev: Array | None = None
    for i, (name, m, T_world_cam) in enumerate(cams):
        if m.distortion_model == "rational_polynomial":
            raise RigError(f"camera {name}: Kalibr has no rational_polynomial model")
        if m.distortion_model == "plumb_bob" and abs(m.dist[4]) > 0:
            raise RigError(f"camera {name}: Kalibr's radtan has no k3 (it is {m.dist[4]:g})")
        dist = m.dist[:4] if m.distortion_model == "plumb_bob" else m.dist
        c: dict[str, Any] = {"camera_model": "pinhole", "intrinsics": [m.fx, m.fy, m.cx, m.cy],
                             "distortion_model": "radtan" if m.distortion_model == "plumb_bob" else "equidistant",
                             "distortion_coeffs": [float(x) for x in dist], "resolution": [m.width, m.height],
                             "rostopic": tp.bag_image(name, compressed=False)}
        if prev is not None:
            c["T_cn_cnm1"] = (invert_T(T_world_cam) @ prev).tolist()
        prev = np.asarray(T_world_cam, float)
        out[f"cam{i}"] = c
    return out


def write_kalibr(path: str | Path, cams: list[tuple[str, CameraModel, Array]]) -> None:
    import yaml

    Path(path).write_text(yaml.safe_dump(kalibr_camchain_dict(cams), sort_keys=False), encoding="utf-8")

