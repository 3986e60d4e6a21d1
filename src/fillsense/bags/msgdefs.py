"""ROS 2 message definitions (``ros2msg`` schema text) of the types fillsense writes.

A schema embedded in an MCAP file must carry the full text of every dependency, each after a
line of exactly 80 ``=`` and a ``MSG: pkg/Type`` line, as rosbag2 writes it; readers such as
``rosbags`` reject shorter separators.
"""

from __future__ import annotations

SEPARATOR = "=" * 80

# Field text of each type, as in its .msg file (nested types spelled pkg/Type).
_FIELDS: dict[str, str] = {
    "builtin_interfaces/Time": "int32 sec\nuint32 nanosec",
    "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id",
    "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/Wrench": "geometry_msgs/Vector3 force\ngeometry_msgs/Vector3 torque",
    "geometry_msgs/WrenchStamped": "std_msgs/Header header\ngeometry_msgs/Wrench wrench",
    "sensor_msgs/CompressedImage": "std_msgs/Header header\nstring format\nuint8[] data",
    "sensor_msgs/Image": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\n"
        "uint8 is_bigendian\nuint32 step\nuint8[] data"
    ),
    "sensor_msgs/JointState": (
        "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\n"
        "float64[] effort"
    ),
    # Seed Robotics fingertip sensors (RH8D hand): counts, not newtons. The ROS 1 message
    # calls the last field is_3D; ROS 2 (rosidl) only allows lower-case field names.
    "sensor_pkg/LoneSensor": (
        "int8 id\nint64 fx\nint64 fy\nint64 fz\nfloat64 abs\nfloat64 yaw\nfloat64 pitch\n"
        "bool is_present\nbool is_3d"
    ),
    "sensor_pkg/AllSensors": "std_msgs/Header header\nint8 length\nsensor_pkg/LoneSensor[] data",
    # The robot's frames and the camera model (issue 47), as in ros2/common_interfaces
    # (c0c0bc5, 2024-11-27) and ros2/geometry2 (1b005c6, 2024-10-15), comments left out.
    # Quaternion's fields carry their default values, as its .msg file writes them.
    "geometry_msgs/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1",
    "geometry_msgs/Transform": (
        "geometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation"
    ),
    "geometry_msgs/TransformStamped": (
        "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/Transform transform"
    ),
    "tf2_msgs/TFMessage": "geometry_msgs/TransformStamped[] transforms",
    "sensor_msgs/RegionOfInterest": (
        "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify"
    ),
    "sensor_msgs/CameraInfo": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\n"
        "float64[] d\nfloat64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\n"
        "uint32 binning_y\nsensor_msgs/RegionOfInterest roi"
    ),
    # A detector's boxes and the node's verdict (issue 47), as in ros-perception/vision_msgs
    # 4.1.1 (e77fa2d, 2024-01-23; Humble and later: ObjectHypothesis.class_id and score),
    # comments left out, same-package types spelled pkg/Type.
    "geometry_msgs/Point": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/Pose": "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation",
    "geometry_msgs/PoseWithCovariance": "geometry_msgs/Pose pose\nfloat64[36] covariance",
    "vision_msgs/ObjectHypothesis": "string class_id\nfloat64 score",
    "vision_msgs/ObjectHypothesisWithPose": (
        "vision_msgs/ObjectHypothesis hypothesis\ngeometry_msgs/PoseWithCovariance pose"
    ),
    "vision_msgs/Point2D": "float64 x\nfloat64 y",
    "vision_msgs/Pose2D": "vision_msgs/Point2D position\nfloat64 theta",
    "vision_msgs/BoundingBox2D": "vision_msgs/Pose2D center\nfloat64 size_x\nfloat64 size_y",
    "vision_msgs/Detection2D": (
        "std_msgs/Header header\nvision_msgs/ObjectHypothesisWithPose[] results\n"
        "vision_msgs/BoundingBox2D bbox\nstring id"
    ),
    "vision_msgs/Detection2DArray": "std_msgs/Header header\nvision_msgs/Detection2D[] detections",
    "vision_msgs/Classification": "std_msgs/Header header\nvision_msgs/ObjectHypothesis[] results",
    # the node's verdict as JSON text (verdict_format: json), as in ros2/common_interfaces
    "std_msgs/String": "string data",
}

_PRIMITIVES = {
    "bool",
    "byte",
    "char",
    "float32",
    "float64",
    "int8",
    "uint8",
    "int16",
    "uint16",
    "int32",
    "uint32",
    "int64",
    "uint64",
    "string",
    "wstring",
}


def _short(datatype: str) -> str:
    """``pkg/msg/Type`` -> ``pkg/Type``."""
    parts = datatype.split("/")
    if len(parts) == 3 and parts[1] == "msg":
        return f"{parts[0]}/{parts[2]}"
    return datatype


def fields(datatype: str) -> list[tuple[str, str]]:
    """(type, name) of each field of ``datatype``, nested types as ``pkg/Type``."""
    key = _short(datatype)
    if key not in _FIELDS:
        raise KeyError(f"no message definition for {datatype!r}; known: {sorted(_FIELDS)}")
    out = []
    for line in _FIELDS[key].splitlines():
        ftype, name = line.split()[:2]  # a third word is the field's default value
        out.append((ftype, name))
    return out


def _dependencies(datatype: str, seen: list[str]) -> list[str]:
    for ftype, _ in fields(datatype):
        base = ftype.split("[")[0]
        if base in _PRIMITIVES or base in seen:
            continue
        seen.append(base)
        _dependencies(base, seen)
    return seen


def msgdef(datatype: str) -> str:
    """Full ``ros2msg`` text of ``datatype`` (``pkg/msg/Type``) with all its dependencies."""
    text = [_FIELDS[_short(datatype)]]
    for dep in _dependencies(datatype, []):
        text += [SEPARATOR, f"MSG: {dep}", _FIELDS[dep]]
    return "\n".join(text) + "\n"


MSGDEFS: dict[str, str] = {f"{t.split('/')[0]}/msg/{t.split('/')[1]}": msgdef(t) for t in _FIELDS}
