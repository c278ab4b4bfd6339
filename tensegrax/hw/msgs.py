"""ROS 2 messages as DDS IDL structs with ROS 2's names and layout, and the DDS participant/QoS setup.

ROS 2 (rmw_cyclonedds) maps ``pkg/msg/Name`` to the DDS type ``pkg::msg::dds_::Name_`` and a ROS topic
``/a/b`` to the DDS topic ``rt/a/b``; samples are XCDR1 (plain CDR, little endian: encapsulation
header 00 01 00 00). Fields and their order are those of the .msg files:

* builtin_interfaces/msg/Time: int32 sec, uint32 nanosec
* std_msgs/msg/Header: Time stamp, string frame_id
* std_msgs/msg/MultiArrayDimension: string label, uint32 size, uint32 stride
* std_msgs/msg/MultiArrayLayout: MultiArrayDimension[] dim, uint32 data_offset
* std_msgs/msg/Float64MultiArray: MultiArrayLayout layout, float64[] data
* geometry_msgs/msg/Point: float64 x, y, z; Quaternion: float64 x, y, z, w; Pose: Point position,
  Quaternion orientation; PoseStamped: Header header, Pose pose
"""

import os
import time
from dataclasses import dataclass, field

import numpy as np
from cyclonedds.idl import IdlStruct
from cyclonedds.idl import types as t


@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: t.int32 = 0
    nanosec: t.uint32 = 0


@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time = field(default_factory=Time)
    frame_id: str = ""


@dataclass
class MultiArrayDimension(IdlStruct, typename="std_msgs::msg::dds_::MultiArrayDimension_"):
    label: str = ""
    size: t.uint32 = 0
    stride: t.uint32 = 0


@dataclass
class MultiArrayLayout(IdlStruct, typename="std_msgs::msg::dds_::MultiArrayLayout_"):
    dim: t.sequence[MultiArrayDimension] = field(default_factory=list)
    data_offset: t.uint32 = 0


@dataclass
class Float64MultiArray(IdlStruct, typename="std_msgs::msg::dds_::Float64MultiArray_"):
    layout: MultiArrayLayout = field(default_factory=MultiArrayLayout)
    data: t.sequence[t.float64] = field(default_factory=list)


@dataclass
class Point(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
    x: t.float64 = 0.0
    y: t.float64 = 0.0
    z: t.float64 = 0.0


@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: t.float64 = 0.0
    y: t.float64 = 0.0
    z: t.float64 = 0.0
    w: t.float64 = 1.0


@dataclass
class Pose(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
    position: Point = field(default_factory=Point)
    orientation: Quaternion = field(default_factory=Quaternion)


@dataclass
class PoseStamped(IdlStruct, typename="geometry_msgs::msg::dds_::PoseStamped_"):
    header: Header = field(default_factory=Header)
    pose: Pose = field(default_factory=Pose)


def ros_topic(name: str) -> str:
    """DDS topic name of the ROS 2 topic ``name`` ("/a/b" or "a/b" -> "rt/a/b")."""
    return "rt/" + name.lstrip("/")


def stamp(now: float | None = None) -> Time:
    now = time.time() if now is None else now
    sec = int(now)
    return Time(sec=sec, nanosec=int(round((now - sec) * 1e9)) % 1_000_000_000)


def pressure_command(p) -> Float64MultiArray:
    """A Float64MultiArray of the 40 pressures [MPa], one dimension labelled "cylinder"."""
    p = [float(x) for x in np.asarray(p, float).ravel()]
    return Float64MultiArray(layout=MultiArrayLayout(dim=[MultiArrayDimension("cylinder", len(p), len(p))]), data=p)


def pose_stamped(position, quat_xyzw=(0.0, 0.0, 0.0, 1.0), frame_id: str = "world", now: float | None = None):
    x, y, z = (float(v) for v in position)
    qx, qy, qz, qw = (float(v) for v in quat_xyzw)
    return PoseStamped(header=Header(stamp=stamp(now), frame_id=frame_id),
                       pose=Pose(position=Point(x, y, z), orientation=Quaternion(qx, qy, qz, qw)))


#: the largest DDS domain id (the RTPS port mapping's, which ROS 2 documents as 0-232)
MAX_DOMAIN = 232


def domain_id(explicit: int | None = None) -> int:
    """The DDS domain: ``explicit`` if given, else ``ROS_DOMAIN_ID`` (ROS 2's variable), else 0; ValueError
    naming its source unless it is an integer in 0-:data:`MAX_DOMAIN`."""
    src, v = ("the DDS domain", explicit) if explicit is not None else \
        ("ROS_DOMAIN_ID", os.environ.get("ROS_DOMAIN_ID", "0"))
    try:
        d = int(v) if not isinstance(v, (bool, float)) else None
    except (TypeError, ValueError):
        d = None
    if d is None or not 0 <= d <= MAX_DOMAIN:
        raise ValueError(f"{src} must be an integer in 0-{MAX_DOMAIN}, got {v!r}")
    return d


LOOPBACK_URI = ("<CycloneDDS><Domain Id=\"any\"><General><Interfaces><NetworkInterface name=\"lo\"/></Interfaces>"
                "<AllowMulticast>false</AllowMulticast></General><Discovery><ParticipantIndex>auto</ParticipantIndex>"
                "<MaxAutoParticipantIndex>40</MaxAutoParticipantIndex><Peers><Peer address=\"127.0.0.1\"/></Peers>"
                "</Discovery></Domain></CycloneDDS>")


def qos_command():
    """Commands: reliable, keep-last 10, XCDR1 (ROS 2's defaults for a command topic)."""
    from cyclonedds.qos import Policy, Qos
    from cyclonedds.util import duration

    return Qos(Policy.Reliability.Reliable(max_blocking_time=duration(milliseconds=100)), Policy.History.KeepLast(10),
               Policy.DataRepresentation(use_cdrv0_representation=True))


def qos_pose():
    """Poses: best effort, keep-last 10 (sensor-data style), XCDR1."""
    from cyclonedds.qos import Policy, Qos

    return Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(10),
               Policy.DataRepresentation(use_cdrv0_representation=True))
