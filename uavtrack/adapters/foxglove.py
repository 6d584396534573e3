"""Build Foxglove well-known protobuf messages from our arrays (frames named per docs/frames.md)."""

from __future__ import annotations

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from numpy.typing import NDArray

from uavtrack.core.camera import CameraModel
from uavtrack.frames import R_from_quat_xyzw, make_T, quat_xyzw_from_R


def _stamp(msg, t_ns: int) -> None:
    msg.timestamp.FromNanoseconds(int(t_ns))


def pose_in_frame(t_ns: int, frame_id: str, T_frame_child: NDArray) -> PoseInFrame:
    """``foxglove.PoseInFrame``: the pose of a child (e.g. the body) in ``frame_id`` (e.g. world)."""
    m = PoseInFrame(frame_id=frame_id)
    _stamp(m, t_ns)
    p, q = T_frame_child[:3, 3], quat_xyzw_from_R(T_frame_child[:3, :3])
    m.pose.position.x, m.pose.position.y, m.pose.position.z = map(float, p)
    m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z, m.pose.orientation.w = map(float, q)
    return m


def T_from_pose_in_frame(m: PoseInFrame) -> NDArray:
    p, o = m.pose.position, m.pose.orientation
    return make_T(R_from_quat_xyzw([o.x, o.y, o.z, o.w]), [p.x, p.y, p.z])


def frame_transform(t_ns: int, parent: str, child: str, T_parent_child: NDArray) -> FrameTransform:
    """``foxglove.FrameTransform`` from ``parent`` to ``child`` (the child's pose in the parent)."""
    m = FrameTransform(parent_frame_id=parent, child_frame_id=child)
    _stamp(m, t_ns)
    p, q = T_parent_child[:3, 3], quat_xyzw_from_R(T_parent_child[:3, :3])
    m.translation.x, m.translation.y, m.translation.z = map(float, p)
    m.rotation.x, m.rotation.y, m.rotation.z, m.rotation.w = map(float, q)
    return m


def T_from_frame_transform(m: FrameTransform) -> NDArray:
    r, t = m.rotation, m.translation
    return make_T(R_from_quat_xyzw([r.x, r.y, r.z, r.w]), [t.x, t.y, t.z])


def compressed_image(t_ns: int, frame_id: str, jpeg: bytes, fmt: str = "jpeg") -> CompressedImage:
    m = CompressedImage(frame_id=frame_id, data=jpeg, format=fmt)
    _stamp(m, t_ns)
    return m


def camera_calibration(t_ns: int, frame_id: str, model: CameraModel) -> CameraCalibration:
    """``foxglove.CameraCalibration`` of a camera model (its ROS distortion model name and D, K, R = I,
    P = [K | 0]: an unrectified image)."""
    m = CameraCalibration(frame_id=frame_id, width=model.width, height=model.height,
                          distortion_model=model.distortion_model)
    _stamp(m, t_ns)
    m.D.extend(float(x) for x in model.dist)
    m.K.extend(float(x) for x in model.K.ravel())
    m.R.extend([1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0])
    P = np.hstack([model.K, np.zeros((3, 1))])
    m.P.extend(float(x) for x in P.ravel())
    return m


def model_from_calibration(m: CameraCalibration) -> CameraModel:
    """The camera model a ``foxglove.CameraCalibration`` describes (as ROS defines CameraInfo:
    :meth:`CameraModel.from_ros`). Raises ValueError for an uncalibrated or unknown one."""
    if len(m.K) != 9:
        raise ValueError(f"K has {len(m.K)} values, not 9")
    return CameraModel.from_ros(m.width, m.height, m.distortion_model, list(m.D), list(m.K),
                                list(m.P) if len(m.P) == 12 else None)
