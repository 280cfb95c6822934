#!/usr/bin/env python3
"""A haptic device driver stand-in on Eclipse Cyclone DDS (PyPI `cyclonedds`), independent of
RustDDS: it speaks one device profile's exact ROS 2 topics and types, presses the tool into the
sphere scene's top, and prints what force came back (JSON on stdout).

    cyclone_device.py PROFILE [--namespace NS] [--seconds S] [--viewer]

With --viewer it also subscribes, as RViz would, to the bridge's surface and tool markers
(visualization_msgs, Humble-and-later layout) and reports what it decoded.

DDS stays on loopback: CYCLONEDDS_URI is set below (no multicast, unicast discovery to
127.0.0.1) unless the caller set one. ROS_DOMAIN_ID is honoured.
"""
import argparse, json, math, os, sys, time
from dataclasses import dataclass, field

os.environ.setdefault(
    "CYCLONEDDS_URI",
    "<CycloneDDS><Domain id='any'><General><Interfaces><NetworkInterface address='127.0.0.1'/>"
    "</Interfaces><AllowMulticast>false</AllowMulticast></General><Discovery>"
    "<ParticipantIndex>auto</ParticipantIndex><MaxAutoParticipantIndex>60</MaxAutoParticipantIndex>"
    "<Peers><Peer address='127.0.0.1'/></Peers></Discovery></Domain></CycloneDDS>",
)

from cyclonedds.domain import DomainParticipant
from cyclonedds.topic import Topic
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.core import Qos, Policy
from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import float32, float64, int32, uint8, uint32, sequence


@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: int32
    nanosec: uint32


@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time
    frame_id: str


@dataclass
class Vector3(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
    x: float64
    y: float64
    z: float64


@dataclass
class Point(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
    x: float64
    y: float64
    z: float64


@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: float64
    y: float64
    z: float64
    w: float64


@dataclass
class Pose(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
    position: Point
    orientation: Quaternion


@dataclass
class PoseStamped(IdlStruct, typename="geometry_msgs::msg::dds_::PoseStamped_"):
    header: Header
    pose: Pose


@dataclass
class Wrench(IdlStruct, typename="geometry_msgs::msg::dds_::Wrench_"):
    force: Vector3
    torque: Vector3


@dataclass
class WrenchStamped(IdlStruct, typename="geometry_msgs::msg::dds_::WrenchStamped_"):
    header: Header
    wrench: Wrench


@dataclass
class OmniFeedback(IdlStruct, typename="omni_msgs::msg::dds_::OmniFeedback_"):
    force: Vector3
    position: Vector3


@dataclass
class MultiArrayDimension(IdlStruct, typename="std_msgs::msg::dds_::MultiArrayDimension_"):
    label: str
    size: uint32
    stride: uint32


@dataclass
class MultiArrayLayout(IdlStruct, typename="std_msgs::msg::dds_::MultiArrayLayout_"):
    dim: sequence[MultiArrayDimension]
    data_offset: uint32


@dataclass
class Float64MultiArray(IdlStruct, typename="std_msgs::msg::dds_::Float64MultiArray_"):
    layout: MultiArrayLayout
    data: sequence[float64]


@dataclass
class ColorRGBA(IdlStruct, typename="std_msgs::msg::dds_::ColorRGBA_"):
    r: float32
    g: float32
    b: float32
    a: float32


@dataclass
class Duration(IdlStruct, typename="builtin_interfaces::msg::dds_::Duration_"):
    sec: int32
    nanosec: uint32


@dataclass
class CompressedImage(IdlStruct, typename="sensor_msgs::msg::dds_::CompressedImage_"):
    header: Header
    format: str
    data: sequence[uint8]


@dataclass
class UVCoordinate(IdlStruct, typename="visualization_msgs::msg::dds_::UVCoordinate_"):
    u: float32
    v: float32


@dataclass
class MeshFile(IdlStruct, typename="visualization_msgs::msg::dds_::MeshFile_"):
    filename: str
    data: sequence[uint8]


# visualization_msgs/Marker as ROS 2 Humble, Jazzy and Kilted define it
@dataclass
class Marker(IdlStruct, typename="visualization_msgs::msg::dds_::Marker_"):
    header: Header
    ns: str
    id: int32
    type: int32
    action: int32
    pose: Pose
    scale: Vector3
    color: ColorRGBA
    lifetime: Duration
    frame_locked: bool
    points: sequence[Point]
    colors: sequence[ColorRGBA]
    texture_resource: str
    texture: CompressedImage
    uv_coordinates: sequence[UVCoordinate]
    text: str
    mesh_resource: str
    mesh_file: MeshFile
    mesh_use_embedded_materials: bool


@dataclass
class MarkerArray(IdlStruct, typename="visualization_msgs::msg::dds_::MarkerArray_"):
    markers: sequence[Marker]


# profile: pose topic, force topic, force type, device units per metre, force → (fx, fy, fz)
PROFILES = {
    "generic": ("incise/tool/pose", "incise/tool/wrench", WrenchStamped, 1.0,
                lambda m: (m.wrench.force.x, m.wrench.force.y, m.wrench.force.z)),
    "omni": ("phantom/pose", "phantom/force_feedback", OmniFeedback, 1000.0,
             lambda m: (m.force.x, m.force.y, m.force.z)),
    "forcedimension": ("fd/ee_pose", "fd/fd_controller/commands", Float64MultiArray, 1.0,
                       lambda m: tuple(m.data[:3])),
    "crtk": ("measured_cp", "servo_cf", WrenchStamped, 1.0,
             lambda m: (m.wrench.force.x, m.wrench.force.y, m.wrench.force.z)),
}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("profile", choices=sorted(PROFILES))
    ap.add_argument("--namespace", default="")
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--viewer", action="store_true",
                    help="also subscribe to the surface and tool markers, as RViz does")
    a = ap.parse_args()
    pose_topic, force_topic, force_type, units, force_of = PROFILES[a.profile]
    ns = a.namespace.strip("/")
    name = lambda t: "rt/" + (ns + "/" if ns else "") + t
    dp = DomainParticipant(int(os.environ.get("ROS_DOMAIN_ID", "0")))
    reliable = Qos(Policy.Reliability.Reliable(max_blocking_time=0), Policy.History.KeepLast(1))
    best_effort = Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(10))
    writer = DataWriter(dp, Topic(dp, name(pose_topic), PoseStamped), qos=reliable)
    reader = DataReader(dp, Topic(dp, name(force_topic), force_type), qos=best_effort)
    viewers = []
    if a.viewer:
        viewers = [(key, DataReader(dp, Topic(dp, "rt/incise/viz/" + key, ty), qos=reliable))
                   for key, ty in (("surface", Marker), ("tool", MarkerArray))]
    seen = {}
    start = time.time()
    received, peak, last = 0, 0.0, None
    # WrenchStamped answering a pose carries that pose's stamp: the round trip device → bridge →
    # haptic loop → bridge → device, once per pose
    sent, rtts = set(), []
    while time.time() - start < a.seconds:
        t = time.time() - start
        # the ball probe from 2 mm above the sphere's top (z = 0.08 m) down to 8 mm deep
        z = max(0.08 + 0.012 - 0.01 * t, 0.08 + 0.01 - 0.008)
        now = time.time()
        stamp = Time(sec=int(now), nanosec=int((now % 1) * 1e9))
        sent.add((stamp.sec, stamp.nanosec))
        writer.write(PoseStamped(
            header=Header(stamp=stamp, frame_id="device"),
            pose=Pose(position=Point(x=0.04 * units, y=0.04 * units, z=z * units),
                      orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))))
        for m in reader.take(N=100):
            h = getattr(m, "header", None)
            if h is not None and (h.stamp.sec, h.stamp.nanosec) in sent:
                sent.discard((h.stamp.sec, h.stamp.nanosec))
                t_now = time.time()
                rtts.append((t_now - (h.stamp.sec + h.stamp.nanosec * 1e-9)) * 1e6)
            f = force_of(m)
            if all(math.isfinite(c) for c in f):
                received += 1
                n = math.sqrt(sum(c * c for c in f))
                peak = max(peak, n)
                last = f
        for key, r in viewers:
            for m in r.take(N=10):
                seen[key] = m
        time.sleep(0.002)
    rtts.sort()
    pct = lambda q: rtts[min(len(rtts) - 1, int(q * len(rtts)))] if rtts else None
    print(json.dumps({"profile": a.profile, "received": received, "peak_n": peak, "last": last,
                      "round_trip_us": {"p50": pct(0.5), "p99": pct(0.99), "max": rtts[-1] if rtts else None,
                                        "samples": len(rtts)},
                      "viewer": {
                          "surface": {"type": seen["surface"].type, "frame": seen["surface"].header.frame_id,
                                      "points": len(seen["surface"].points), "colors": len(seen["surface"].colors)}
                          if "surface" in seen else None,
                          "tool": [{"type": m.type, "frame": m.header.frame_id, "scale": [m.scale.x, m.scale.y, m.scale.z]}
                                   for m in seen["tool"].markers] if "tool" in seen else None,
                      }}))


if __name__ == "__main__":
    sys.exit(main())
