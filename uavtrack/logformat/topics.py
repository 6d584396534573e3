"""Every topic name, schema name and JSON schema of uavtrack logs, defined once (docs/log-format.md).

Recordings (``uavtrack sim record``, and the recording part of ``uavtrack fly``) and run logs
(``uavtrack replay`` / ``uavtrack fly`` outputs) are written and read through
:mod:`uavtrack.logformat.recording` and :mod:`uavtrack.logformat.runlog`; no other file spells a
topic. A topic with a name in it (a camera, an estimate source, a MAVLink message type) is a
function here, and its parser is beside it.
"""

from __future__ import annotations

import json
from typing import Any

# -- recordings -----------------------------------------------------------------------------------
IMU = "/imu"
TF = "/tf"
TRUTH_POSE = "/truth/pose"
TRUTH_STATE = "/truth/state"
TRUTH_TARGET_POSE = "/truth/target/pose"  # the landing board's pose (a car's roof), foxglove.PoseInFrame, world
TRUTH_PREFIX = "/truth/"
TRUTH_MARKERS_PREFIX = "/truth/markers/"
CAM_PREFIX = "/cam/"


def cam_image(camera: str) -> str:
    """``/cam/<camera>/image``: foxglove.CompressedImage (JPEG), stamped at the exposure time."""
    return f"{CAM_PREFIX}{camera}/image"


def cam_calibration(camera: str) -> str:
    """``/cam/<camera>/calibration``: foxglove.CameraCalibration, once a second."""
    return f"{CAM_PREFIX}{camera}/calibration"


def truth_markers(camera: str) -> str:
    """``/truth/markers/<camera>``: per external image, each marker's visible fraction (evaluation only)."""
    return f"{TRUTH_MARKERS_PREFIX}{camera}"


def camera_of_image_topic(topic: str) -> str | None:
    """The camera name of a ``/cam/<camera>/image`` topic, else None."""
    if topic.startswith(CAM_PREFIX) and topic.endswith("/image"):
        name = topic[len(CAM_PREFIX):-len("/image")]
        return name if name and "/" not in name else None
    return None


def is_calibration_topic(topic: str) -> bool:
    return topic.startswith(CAM_PREFIX) and topic.endswith("/calibration")


# -- run topics ------------------------------------------------------------------------------------
ESTIMATE_SOURCES = ("rig", "odometry", "fused")
CONTROL_COMMAND = "/control/command"
TARGET_POSE = "/estimate/target/pose"  # foxglove.PoseInFrame, world: the target filter's board pose
TARGET_STATE = "/estimate/target/state"  # JSON uavtrack.TargetState
TIMING = "/timing"
EVENTS = "/events"
MAVLINK_PREFIX = "/mavlink/"


def estimate_pose(source: str) -> str:
    """``/estimate/<source>/pose``: foxglove.PoseInFrame in ``world`` (valid estimates only)."""
    return f"/estimate/{source}/pose"


def estimate_state(source: str) -> str:
    """``/estimate/<source>/state``: JSON uavtrack.EstimateState (every estimate, valid or not)."""
    return f"/estimate/{source}/state"


def estimate_topic_parts(topic: str) -> tuple[str, str] | None:
    """(source, "pose" | "state") of an estimate topic of a known source, else None."""
    parts = topic.split("/")
    if len(parts) == 4 and parts[0] == "" and parts[1] == "estimate" and parts[2] in ESTIMATE_SOURCES \
            and parts[3] in ("pose", "state"):
        return parts[2], parts[3]
    return None


def mavlink_raw(direction: str) -> str:
    """``/mavlink/in`` or ``/mavlink/out``: raw MAVLink 2 packets."""
    return f"{MAVLINK_PREFIX}{direction}"


def mavlink_decoded(msg_type: str) -> str:
    """``/mavlink/<TYPE>``: JSON of every decoded message of that type, with its direction."""
    return f"{MAVLINK_PREFIX}{msg_type}"



# -- ROS 2 bags (read by uavtrack.logformat.source; the simulator's bag writer uses the names a
# camera driver, an IMU driver and a mocap bridge commonly publish) -----------------------------
ROS_TF_STATIC = "/tf_static"
BAG_IMU = "/imu/data"
BAG_TRUTH = "/mocap/pose"


def bag_image(camera: str, compressed: bool = True) -> str:
    """``/<camera>/image_raw[/compressed]``, image_transport's names."""
    return f"/{camera}/image_raw" + ("/compressed" if compressed else "")


def bag_camera_info(camera: str) -> str:
    return f"/{camera}/camera_info"


# -- schemas ---------------------------------------------------------------------------------------
IMU_SCHEMA_NAME = "uavtrack.Imu"
IMU_SCHEMA: dict[str, Any] = {
    "type": "object",
    "title": IMU_SCHEMA_NAME,
    "description": "IMU sample in the body frame (FLU). Specific force: +9.81 on z at rest.",
    "properties": {
        "timestamp_ns": {"type": "integer"},
        "frame_id": {"type": "string"},
        "angular_velocity": {"type": "object", "description": "rad/s",
                             "properties": {k: {"type": "number"} for k in "xyz"}},
        "linear_acceleration": {"type": "object", "description": "m/s^2",
                                "properties": {k: {"type": "number"} for k in "xyz"}},
    },
}
IMU_SCHEMA_BYTES = json.dumps(IMU_SCHEMA).encode()  # as the writer registers it (a converted stream's)
TRUTH_STATE_SCHEMA_NAME = "uavtrack.TruthState"
TRUTH_STATE_SCHEMA: dict[str, Any] = {
    "type": "object",
    "title": TRUTH_STATE_SCHEMA_NAME,
    "description": "Simulator truth: world-frame velocity and acceleration, body angular velocity, phase label, "
                   "and in a closed loop with weather the air's velocity at the vehicle (world) [m/s].",
    "properties": {
        "timestamp_ns": {"type": "integer"},
        "velocity": {"type": "array", "items": {"type": "number"}},
        "acceleration": {"type": "array", "items": {"type": "number"}},
        "angular_velocity_body": {"type": "array", "items": {"type": "number"}},
        "phase": {"type": "string"},
        "air_velocity": {"type": "array", "items": {"type": "number"}},
    },
}
MARKERS_SCHEMA_NAME = "uavtrack.MarkerTruth"
MARKERS_SCHEMA: dict[str, Any] = {
    "type": "object",
    "title": MARKERS_SCHEMA_NAME,
    "description": "Per external image: each marker's unhidden silhouette fraction and whether it is fully in frame.",
    "properties": {
        "timestamp_ns": {"type": "integer"},
        "camera": {"type": "string"},
        "markers": {"type": "array", "items": {"type": "object", "properties": {
            "name": {"type": "string"}, "visible_fraction": {"type": "number"}, "in_frame": {"type": "boolean"}}}},
    },
}
ESTIMATE_SCHEMA_NAME = "uavtrack.EstimateState"
ESTIMATE_SCHEMA: dict[str, Any] = {
    "type": "object", "title": ESTIMATE_SCHEMA_NAME,
    "description": "A pose estimate's validity, covariance (6x6 row-major over [dtheta, dp], world axes, rad and m) "
                   "and diagnostics.",
    "properties": {
        "timestamp_ns": {"type": "integer"}, "source": {"type": "string"}, "valid": {"type": "boolean"},
        "mode": {"type": "string"}, "covariance": {"type": "array", "items": {"type": "number"}},
        "velocity": {"type": ["array", "null"], "items": {"type": "number"}},
        "sources": {"type": "array", "items": {"type": "string"}}, "diag": {"type": "object"},
    },
}
TARGET_SCHEMA_NAME = "uavtrack.TargetState"
TARGET_SCHEMA: dict[str, Any] = {
    "type": "object", "title": TARGET_SCHEMA_NAME,
    "description": "The landing target in one onboard frame: the filter's status (unseen, tracking, predicting, "
                   "lost), board position [m] / velocity [m/s] / yaw [rad] / yaw rate [rad/s] in the world with "
                   "the 8x8 covariance over [p, v, yaw, yaw_rate]; this frame's detection: markers, reprojection "
                   "RMS [px], the board's position and rotation vector in the camera [m, rad] with its 6x6 "
                   "covariance over [dtheta, dt], and the gate's verdict.",
    "properties": {
        "timestamp_ns": {"type": "integer"}, "status": {"type": "string"}, "detected": {"type": "boolean"},
        "position": {"type": "array", "items": {"type": ["number", "null"]}},
        "velocity": {"type": "array", "items": {"type": ["number", "null"]}},
        "yaw": {"type": ["number", "null"]}, "yaw_rate": {"type": ["number", "null"]},
        "covariance": {"type": "array", "items": {"type": ["number", "null"]}},
        "since_detection_s": {"type": ["number", "null"]}, "markers": {"type": "integer"},
        "rms_px": {"type": ["number", "null"]},
        "t_cam_pad": {"type": ["array", "null"], "items": {"type": "number"}},
        "r_cam_pad": {"type": ["array", "null"], "items": {"type": "number"}},
        "cov_cam": {"type": ["array", "null"], "items": {"type": "number"}},
        "gate": {"type": "string"},
    },
}
COMMAND_SCHEMA_NAME = "uavtrack.ControlCommand"
COMMAND_SCHEMA: dict[str, Any] = {
    "type": "object", "title": COMMAND_SCHEMA_NAME,
    "description": "PBVS controller output: state, world-frame velocity setpoint [m/s], yaw rate about world z [rad/s], "
                   "task error (x, y, z [m], yaw [rad]), the disturbance rejection's velocity offset "
                   "(lateral integral, plus the observer's unless sent as an acceleration; x, y [m/s], world), "
                   "the acceleration feed-forward sent with the velocity (x, y, z [m/s^2], world; null: none).",
    "properties": {
        "timestamp_ns": {"type": "integer"}, "state": {"type": "string"},
        "velocity": {"type": "array", "items": {"type": "number"}}, "yaw_rate": {"type": "number"},
        "error": {"type": "array", "items": {"type": ["number", "null"]}}, "request": {"type": ["string", "null"]},
        "disturbance": {"type": "array", "items": {"type": "number"}},
        "acceleration": {"type": ["array", "null"], "items": {"type": "number"}},
    },
}
TIMING_SCHEMA_NAME = "uavtrack.StageTiming"
TIMING_SCHEMA: dict[str, Any] = {
    "type": "object", "title": TIMING_SCHEMA_NAME,
    "description": "Milliseconds per pipeline stage for one frame set; latency_ms from image stamp to setpoint.",
    "additionalProperties": {"type": ["number", "integer", "null"]}}
EVENT_SCHEMA_NAME = "uavtrack.Event"
EVENT_SCHEMA: dict[str, Any] = {
    "type": "object", "title": EVENT_SCHEMA_NAME,
    "properties": {"timestamp_ns": {"type": "integer"}, "kind": {"type": "string"}, "text": {"type": "string"}}}
MAVLINK_SCHEMA_NAME = "uavtrack.MavlinkMessage"
MAVLINK_JSON_SCHEMA: dict[str, Any] = {
    "type": "object", "title": MAVLINK_SCHEMA_NAME,
    "description": "A decoded MAVLink message (pymavlink to_dict) with its direction (in/out)."}
MAVLINK_ENCODING = "mavlink2"

# -- metadata and attachments ----------------------------------------------------------------------
RIG_ATTACHMENT = "rig.toml"
SCENARIO_ATTACHMENT = "scenario.toml"
META = "uavtrack"  # kind (recording | replay | flight), version, rig, scenario, ...
META_INPUT = "uavtrack.input"  # a replay output: the input recording's "uavtrack" metadata
META_REPLAY = "uavtrack.replay"  # a replay output: frame sets, log / wall seconds, interrupted, read problems
META_FLIGHT = "uavtrack.flight"  # a flight output: touchdown, final state, interrupted
META_RECORD = "uavtrack.record"  # a recording: whether it was stopped early, the seconds recorded
# 3: JPEGs with restart intervals tiling the MCU rows (regions decodable on their own)
RECORDING_FORMAT = "3"
