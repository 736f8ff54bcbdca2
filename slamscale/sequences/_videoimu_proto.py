"""The VideoIMUCapture protobuf schema (DavidGillsjo/VideoIMUCapture-Android ``protobuf/recording.proto``, proto3,
package ``videoimu``), built as a descriptor in Python with that file's message names and field numbers, in a
private descriptor pool (so it never collides with a ``recording_pb2`` module the user may also import).

``video_meta.pb3`` is a sequence of serialized ``VideoCaptureData`` messages written one after another (the app
writes a header message, then one message per IMU sample and per frame); protobuf parses such a concatenation as
one merged message (repeated fields appended), so ``VideoCaptureData.FromString(whole_file)`` reads it.
"""

from __future__ import annotations

import functools

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory, timestamp_pb2

__all__ = ["messages"]

_F = descriptor_pb2.FieldDescriptorProto
_OPTIONAL, _REPEATED = _F.LABEL_OPTIONAL, _F.LABEL_REPEATED
_TYPES = {"float": _F.TYPE_FLOAT, "int64": _F.TYPE_INT64, "int32": _F.TYPE_INT32, "bool": _F.TYPE_BOOL,
          "string": _F.TYPE_STRING}

# message -> [(field, number, type, repeated)]; a type that is not a scalar names a message or an enum
_SCHEMA = {
    "CameraInfo": [
        ("intrinsic_params", 1, "float", True), ("distortion_params", 2, "float", True),
        ("optical_image_stabilization", 3, "bool", False), ("video_stabilization", 4, "bool", False),
        ("distortion_correction", 10, "bool", False), ("sensor_orientation", 14, "int32", False),
        ("focus_calibration", 5, "enum:.videoimu.CameraInfo.FocusCalibration", False),
        ("timestamp_source", 6, "enum:.videoimu.CameraInfo.TimestampSource", False),
        ("lens_pose_reference", 7, "enum:.videoimu.CameraInfo.LensPoseReference", False),
        ("lens_pose_rotation", 8, "float", True), ("lens_pose_translation", 9, "float", True),
        ("resolution", 11, ".videoimu.CameraInfo.Size", False),
        ("pre_correction_active_array_size", 12, ".videoimu.CameraInfo.Size", False),
        ("original_intrinsic_params", 13, "float", True),
    ],
    "CameraInfo.Size": [("width", 1, "int32", False), ("height", 2, "int32", False)],
    "VideoFrameToTimestamp": [("time_us", 1, "int64", False), ("frame_nbr", 2, "int64", False)],
    "VideoFrameMetaData": [
        ("time_ns", 1, "int64", False), ("frame_number", 2, "int64", False), ("exposure_time_ns", 3, "int64", False),
        ("frame_duration_ns", 4, "int64", False), ("frame_readout_ns", 5, "int64", False), ("iso", 6, "int32", False),
        ("focal_length_mm", 7, "float", False), ("est_focal_length_pix", 8, "float", False),
        ("focus_distance_diopters", 9, "float", False),
        ("OIS_samples", 10, ".videoimu.VideoFrameMetaData.OISSample", True), ("focus_locked", 11, "bool", False),
    ],
    "VideoFrameMetaData.OISSample": [("time_ns", 1, "int64", False), ("x_shift", 2, "float", False),
                                     ("y_shift", 3, "float", False)],
    "IMUInfo": [("gyro_info", 1, "string", False), ("gyro_resolution", 2, "float", False),
                ("accel_info", 3, "string", False), ("accel_resolution", 4, "float", False),
                ("sample_frequency", 5, "float", False), ("placement", 6, "float", True)],
    "IMUData": [
        ("time_ns", 1, "int64", False), ("gyro", 2, "float", True), ("gyro_drift", 3, "float", True),
        ("accel", 4, "float", True), ("accel_bias", 5, "float", True),
        ("gyro_accuracy", 6, "enum:.videoimu.IMUData.Accuracy", False),
        ("accel_accuracy", 7, "enum:.videoimu.IMUData.Accuracy", False),
    ],
    "VideoCaptureData": [
        ("time", 1, ".google.protobuf.Timestamp", False), ("camera_meta", 2, ".videoimu.CameraInfo", False),
        ("imu_meta", 3, ".videoimu.IMUInfo", False), ("imu", 4, ".videoimu.IMUData", True),
        ("video_meta", 5, ".videoimu.VideoFrameMetaData", True),
    ],
    "MessageWrapper": [
        ("camera_meta", 1, ".videoimu.CameraInfo", False), ("imu_data", 2, ".videoimu.IMUData", False),
        ("imu_meta", 3, ".videoimu.IMUInfo", False), ("frame_meta", 4, ".videoimu.VideoFrameMetaData", False),
        ("frame_time", 5, ".videoimu.VideoFrameToTimestamp", False),
    ],
}
_ENUMS = {
    "CameraInfo": {"FocusCalibration": ["UNCALIBRATED", "APPROXIMATE", "CALIBRATED"],
                   "TimestampSource": ["UNKNOWN", "REALTIME"],
                   "LensPoseReference": ["PRIMARY_CAMERA", "GYROSCOPE", "UNDEFINED"]},
    "IMUData": {"Accuracy": ["UNRELIABLE", "LOW", "MEDIUM", "HIGH"]},
}
_ONEOF = {"MessageWrapper": "msg"}


def _message(name: str) -> descriptor_pb2.DescriptorProto:
    msg = descriptor_pb2.DescriptorProto(name=name.split(".")[-1])
    if name in _ONEOF:
        msg.oneof_decl.add(name=_ONEOF[name])
    for field, number, kind, repeated in _SCHEMA[name]:
        f = msg.field.add(name=field, number=number, label=_REPEATED if repeated else _OPTIONAL)
        if kind in _TYPES:
            f.type = _TYPES[kind]
        elif kind.startswith("enum:"):
            f.type, f.type_name = _F.TYPE_ENUM, kind[5:]
        else:
            f.type, f.type_name = _F.TYPE_MESSAGE, kind
        if name in _ONEOF:
            f.oneof_index = 0
    for enum_name, values in _ENUMS.get(name, {}).items():
        enum = msg.enum_type.add(name=enum_name)
        for number, value in enumerate(values):
            enum.value.add(name=value, number=number)
    for nested in (n for n in _SCHEMA if n.startswith(name + ".")):
        msg.nested_type.append(_message(nested))
    return msg


@functools.cache
def messages() -> dict[str, type]:
    """The message classes by name: ``VideoCaptureData``, ``CameraInfo``, ``VideoFrameMetaData``, ``IMUData``, ..."""
    pool = descriptor_pool.DescriptorPool()
    timestamp_file = descriptor_pb2.FileDescriptorProto()
    timestamp_pb2.DESCRIPTOR.CopyToProto(timestamp_file)
    pool.Add(timestamp_file)
    recording = descriptor_pb2.FileDescriptorProto(name="slamscale/videoimu/recording.proto", package="videoimu",
                                                   syntax="proto3", dependency=[timestamp_file.name])
    for name in _SCHEMA:
        if "." not in name:
            recording.message_type.append(_message(name))
    pool.Add(recording)
    return {name: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"videoimu.{name}"))
            for name in _SCHEMA if "." not in name}
