"""The log format's one owner: topic names, schemas, and the readers and writers of recordings and
run logs (docs/log-format.md). Every other module reads and writes logs through this package."""

from uavtrack.logformat import topics
from uavtrack.logformat.recording import (ImageMsg, frame_sets_of, ImuSample, RecordingWriter, Truth, image_from_message,
                                          image_topics, imu_from_message, in_stamp_order, is_imu, message_stamp, is_truth_or_static, iter_images,
                                          load_marker_truth, load_rig_from_log, load_truth, rig_from_attachments)
from uavtrack.logformat.runlog import RunLogWriter, RunTopics, encode_json, read_run_topics

__all__ = ["topics", "ImageMsg", "frame_sets_of", "ImuSample", "RecordingWriter", "Truth", "image_from_message", "image_topics",
           "imu_from_message", "in_stamp_order", "is_imu", "message_stamp", "is_truth_or_static", "iter_images", "load_marker_truth", "load_rig_from_log",
           "load_truth", "rig_from_attachments", "RunLogWriter", "RunTopics", "encode_json", "read_run_topics"]
