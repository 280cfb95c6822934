#!/usr/bin/env python3
"""Replicas of the real haptic device drivers on Eclipse Cyclone DDS (PyPI `cyclonedds`),
independent of RustDDS and of incise's own profiles: each is written from its driver's source
(cited in DRIVERS below, file:line): its topics, types, units, frames and QoS, and what it does
with what it receives. JSON on stdout.

    cyclone_device.py press DRIVER [--namespace NS] [--seconds S] [--at X,Y] [--depth D]
                      [--viewer]
    cyclone_device.py listen DRIVER [--namespace NS] [--seconds S]

`press`: the driver's side of a device whose handle goes down onto the sphere scene's top
(z = 0.08 m, world frame) at (X, Y): it publishes poses as the driver does (its units, its base
frame, its QoS) and renders the forces it receives as the driver would (the forward controller
drops commands of the wrong length, the dVRK turns a body wrench with the handle unless told
otherwise, the touch-wrench driver renders only while the white button is held); it reports the
rendered force in the world frame, where the bridge drew the tool (/tf) and what the bridge said
on /rosout. With --viewer it also decodes the surface and tool markers as RViz does.

`listen`: what a consumer of the driver's topics receives (poses, grasper state) and /clock, with
arrival times: for `incise replay --ros`, which plays a recorded device as its driver.

DDS stays on loopback: CYCLONEDDS_URI is set below (no multicast, unicast discovery to
127.0.0.1) unless the caller set one. ROS_DOMAIN_ID is honoured.
"""
import argparse, collections, json, math, os, statistics, sys, time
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



@dataclass
class Bool(IdlStruct, typename="std_msgs::msg::dds_::Bool_"):
    data: bool


@dataclass
class OmniButtonEvent(IdlStruct, typename="omni_msgs::msg::dds_::OmniButtonEvent_"):
    grey_button: int32
    white_button: int32


@dataclass
class JointState(IdlStruct, typename="sensor_msgs::msg::dds_::JointState_"):
    header: Header
    name: sequence[str]
    position: sequence[float64]
    velocity: sequence[float64]
    effort: sequence[float64]


@dataclass
class Clock(IdlStruct, typename="rosgraph_msgs::msg::dds_::Clock_"):
    clock: Time


@dataclass
class Transform(IdlStruct, typename="geometry_msgs::msg::dds_::Transform_"):
    translation: Vector3
    rotation: Quaternion


@dataclass
class TransformStamped(IdlStruct, typename="geometry_msgs::msg::dds_::TransformStamped_"):
    header: Header
    child_frame_id: str
    transform: Transform


@dataclass
class TFMessage(IdlStruct, typename="tf2_msgs::msg::dds_::TFMessage_"):
    transforms: sequence[TransformStamped]


# rcl_interfaces/msg/Log, what /rosout carries
@dataclass
class Log(IdlStruct, typename="rcl_interfaces::msg::dds_::Log_"):
    stamp: Time
    level: uint8
    name: str
    msg: str
    file: str
    function: str
    line: uint32


def qos(reliable=True, depth=1, transient_local=False):
    """rclcpp::QoS(depth) and its variants as Cyclone takes them."""
    policies = [Policy.Reliability.Reliable(max_blocking_time=0) if reliable
                else Policy.Reliability.BestEffort, Policy.History.KeepLast(depth)]
    policies.append(Policy.Durability.TransientLocal if transient_local else Policy.Durability.Volatile)
    return Qos(*policies)


def rot_z(a):
    """Rotation about z by a, as rows."""
    c, s = math.cos(a), math.sin(a)
    return ((c, -s, 0.0), (s, c, 0.0), (0.0, 0.0, 1.0))


IDENTITY = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


def mul(m, v):
    return tuple(sum(m[i][k] * v[k] for k in range(3)) for i in range(3))


def transpose(m):
    return tuple(tuple(m[k][i] for k in range(3)) for i in range(3))


def quat_to_matrix(q):
    x, y, z, w = q
    return ((1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)),
            (2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)),
            (2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)))


# Each driver as its source has it. `base`: the driver's base frame in the world (rotation rows,
# offset m): world = base · p + offset. `pose_qos` is the driver's publisher's, `force_qos` its
# subscription's. `render(msg, state)` → the force (N, base axes) the driver would command, or
# None when it drops the message.
DRIVERS = {
    # any driver of the standard messages in the world frame: the generic profile's contract
    "generic": dict(
        pose="incise/tool/pose", pose_qos=qos(True, 10), units=1.0, base=(IDENTITY, (0, 0, 0)),
        frame="world", force="incise/tool/wrench", force_type=WrenchStamped, force_qos=qos(True, 10),
        render=lambda m, st: (m.wrench.force.x, m.wrench.force.y, m.wrench.force.z)),
    # IvoD1998/Geomagic_Touch_ROS2 @ cd0cdba omni_common/src/omni_state.cpp:
    # :133 pose PoseStamped "phantom/pose" depth 1; :246-248 position / 1000 → metres;
    # :244 frame_id = reference_frame (:97 "/map"); :126 subscription OmniFeedback
    # "phantom/force_feedback" depth 1 (reliable); :189-191 force = feedback.force (−0.001·v);
    # :112 OmniButtonEvent "phantom/button" depth 100, on a change (:252-269)
    "omni": dict(
        pose="phantom/pose", pose_qos=qos(True, 1), units=1.0, base=(IDENTITY, (0, 0, 0)),
        frame="/map", force="phantom/force_feedback", force_type=OmniFeedback, force_qos=qos(True, 1),
        render=lambda m, st: (m.force.x, m.force.y, m.force.z),
        grip=("phantom/button", OmniButtonEvent, qos(True, 100))),
    # AleBarte/Geomagic_Touch_ROS2_Drivers @ 4bdd2e1 omni_common/src/omni_state.cpp:
    # :33-36 pose "touch0/pose" depth 10; :191-193 metres; :8, :189 frame "omni_base";
    # :49-54 WrenchStamped "touch/force_feedback" depth 10; :119-127 the force is rendered only
    # while the white button (buttons[1]) is held; :18-21 "touch/button_event" depth 10
    "touch-wrench": dict(
        pose="touch0/pose", pose_qos=qos(True, 10), units=1.0, base=(IDENTITY, (0, 0, 0)),
        frame="omni_base", force="touch/force_feedback", force_type=WrenchStamped,
        force_qos=qos(True, 10),
        render=lambda m, st: (m.wrench.force.x, m.wrench.force.y, m.wrench.force.z)
        if st["white"] else (0.0, 0.0, 0.0),
        grip=("touch/button_event", OmniButtonEvent, qos(True, 10)), hold_white=True),
    # ICube-Robotics/forcedimension_ros2 @ 5b6b976: ee_pose_broadcaster.cpp:151-153 "ee_pose"
    # SystemDefaultsQoS in namespace fd (fd.launch.py:64); :262 frame "fd_base"; fd.launch.py:75-78
    # world → fd_base yaw π; fd_controllers.yaml:29-32 joints fd_x, fd_y, fd_z;
    # ros2_controllers forward_controllers_base.cpp:74 "~/commands" SystemDefaultsQoS, :157 a
    # command whose size is not the number of interfaces is an error (not applied);
    # ee_pose_broadcaster.cpp:159-160 std_msgs/Bool "button_state"
    "forcedimension": dict(
        pose="/fd/ee_pose", pose_qos=qos(True, 1), units=1.0, base=(rot_z(math.pi), (0, 0, 0)),
        frame="fd_base", force="/fd/fd_controller/commands", force_type=Float64MultiArray,
        force_qos=qos(True, 1), interfaces=3,
        render=lambda m, st: tuple(m.data[:3]) if len(m.data) == 3 else None,
        grip=("/fd/button_state", Bool, qos(True, 1))),
    # the same with fd_controllers.yaml:29-38 for an omega.7: seven interfaces
    # (fd_x, fd_y, fd_z, fd_roll, fd_pitch, fd_yaw, fd_clutch)
    "forcedimension-omega7": dict(
        pose="/fd/ee_pose", pose_qos=qos(True, 1), units=1.0, base=(rot_z(math.pi), (0, 0, 0)),
        frame="fd_base", force="/fd/fd_controller/commands", force_type=Float64MultiArray,
        force_qos=qos(True, 1), interfaces=7,
        render=lambda m, st: tuple(m.data[:3]) if len(m.data) == 7 else None,
        grip=("/fd/button_state", Bool, qos(True, 1))),
    # jhu-dvrk/sawIntuitiveResearchKit @ 9e535e6 + jhu-cisst/cisst-ros @ 73aca61, in the arm's
    # namespace: arm.cpp:368 "measured_cp" PoseStamped (crtk bridge :456-462), queue 100
    # (mtsROSBridge.h:812); arm.cpp:259 frame "<arm>_base"; arm.cpp:407-408 "body/servo_cf"
    # WrenchStamped (crtk bridge :382-386), subscribed depth 1 (mtsROSBridge.h:301-304);
    # arm.cpp:1960-1975 a body wrench is turned by the handle's orientation unless
    # "body/set_cf_orientation_absolute" (system_ROS.cpp:161-163, std_msgs/Bool) is true;
    # mtsIntuitiveResearchKitMTM.cpp:125 "gripper/measured_js" JointState
    "dvrk-mtm": dict(
        pose="measured_cp", pose_qos=qos(True, 100), units=1.0, base=(IDENTITY, (0, 0, 0)),
        frame="{ns}_base", force="body/servo_cf", force_type=WrenchStamped, force_qos=qos(True, 1),
        render=lambda m, st: (lambda f: f if st["absolute"] else mul(st["handle"], f))(
            (m.wrench.force.x, m.wrench.force.y, m.wrench.force.z)),
        grip=("gripper/measured_js", JointState, qos(True, 100)),
        absolute="body/set_cf_orientation_absolute",
        # the handle held turned 90° about x: a body wrench then differs from a spatial one
        handle_q=(math.sin(math.pi / 4), 0.0, 0.0, math.cos(math.pi / 4))),
}


def take(reader, n):
    """The valid samples (a writer that goes away leaves invalid ones: disposals)."""
    return [m for m in reader.take(N=n) if type(m).__name__ != "InvalidSample"]


def topic_name(ns, t):
    if t.startswith("/"):
        return "rt" + t
    ns = ns.strip("/")
    return "rt/" + (ns + "/" if ns else "") + t


def stamp_now():
    now = time.time()
    return Time(sec=int(now), nanosec=int((now % 1) * 1e9))


def press(a, dp, d):
    ns = a.namespace
    name = lambda t: topic_name(ns, t)
    writer = DataWriter(dp, Topic(dp, name(d["pose"]), PoseStamped), qos=d["pose_qos"])
    reader = DataReader(dp, Topic(dp, name(d["force"]), d["force_type"]), qos=d["force_qos"])
    grip_writer = None
    if "grip" in d:
        g_topic, g_type, g_qos = d["grip"]
        grip_writer = DataWriter(dp, Topic(dp, name(g_topic), g_type), qos=g_qos)
    absolute_reader = None
    if "absolute" in d:
        absolute_reader = DataReader(dp, Topic(dp, name(d["absolute"]), Bool), qos=qos(True, 1))
    tf_reader = DataReader(dp, Topic(dp, "rt/tf", TFMessage), qos=qos(False, 10))
    tf_static_reader = DataReader(dp, Topic(dp, "rt/tf_static", TFMessage),
                                  qos=qos(True, 10, transient_local=True))
    rosout = DataReader(dp, Topic(dp, "rt/rosout", Log), qos=qos(True, 1000))
    viewers = []
    if a.viewer:
        viewers = [(key, DataReader(dp, Topic(dp, "rt/incise/viz/" + key, ty), qos=qos(True, 10)))
                   for key, ty in (("surface", Marker), ("tool", MarkerArray))]
    base, offset = d["base"]
    frame = d["frame"].replace("{ns}", ns.strip("/").split("/")[-1])
    handle_q = d.get("handle_q", (0.0, 0.0, 0.0, 1.0))
    state = {"white": False, "absolute": False, "handle": quat_to_matrix(handle_q)}
    x, y = a.at
    seen, tool_tf, static_tf, logs = {}, {}, {}, []
    start = time.time()
    received, rendered, dropped, peak, last = 0, 0, 0, 0.0, None
    # the newest rendered forces: their median is the held press (one sample may be the fade
    # of a model that went stale on a loaded machine)
    recent = collections.deque(maxlen=50)
    sent, rtts = set(), []
    buttons_sent = None
    while time.time() - start < a.seconds:
        t = time.time() - start
        # the 1 cm ball's centre from 2 mm above touching the sphere's top (z = 0.08 m) down to
        # `depth` into it, at 1 cm/s (a negative depth hovers above)
        z = max(0.09 + 0.002 - 0.01 * t, 0.09 - a.depth)
        world = (x, y, z)
        # the driver publishes its base-frame position in its units: p = baseᵀ (world − offset)
        p = mul(transpose(base), tuple(world[i] - offset[i] for i in range(3)))
        stamp = stamp_now()
        sent.add((stamp.sec, stamp.nanosec))
        writer.write(PoseStamped(
            header=Header(stamp=stamp, frame_id=frame),
            pose=Pose(position=Point(x=p[0] * d["units"], y=p[1] * d["units"], z=p[2] * d["units"]),
                      orientation=Quaternion(x=handle_q[0], y=handle_q[1], z=handle_q[2], w=handle_q[3]))))
        if grip_writer is not None:
            white = bool(d.get("hold_white"))
            state["white"] = white
            g_topic, g_type, _ = d["grip"]
            # button drivers publish on a change (omni_state.cpp:252-269); a late subscriber
            # would miss it, so the replica repeats it every 0.5 s as a user pressing again would
            if g_type is OmniButtonEvent and (buttons_sent is None or time.time() - buttons_sent > 0.5):
                grip_writer.write(OmniButtonEvent(grey_button=0, white_button=int(white)))
                buttons_sent = time.time()
            elif g_type is JointState:
                grip_writer.write(JointState(header=Header(stamp=stamp, frame_id=""), name=["gripper"],
                                             position=[1.0], velocity=[], effort=[]))
            elif g_type is Bool and (buttons_sent is None or time.time() - buttons_sent > 0.5):
                grip_writer.write(Bool(data=False))
                buttons_sent = time.time()
        if absolute_reader is not None:
            for m in take(absolute_reader, 10):
                state["absolute"] = bool(m.data)
        for m in take(reader, 100):
            received += 1
            h = getattr(m, "header", None)
            if h is not None and (h.stamp.sec, h.stamp.nanosec) in sent:
                sent.discard((h.stamp.sec, h.stamp.nanosec))
                rtts.append((time.time() - (h.stamp.sec + h.stamp.nanosec * 1e-9)) * 1e6)
            f = d["render"](m, state)
            if f is None:
                dropped += 1
                continue
            if all(math.isfinite(c) for c in f):
                rendered += 1
                fw = mul(base, f)  # the rendered force in world axes
                n = math.sqrt(sum(c * c for c in fw))
                if n > peak:
                    peak = n
                last = fw
                recent.append(fw)
        for m in take(tf_reader, 100):
            for tr in m.transforms:
                if tr.child_frame_id.startswith("incise_tool_"):
                    v = tr.transform.translation
                    tool_tf[tr.child_frame_id] = {"parent": tr.header.frame_id,
                                                  "xyz": [v.x, v.y, v.z], "expected": list(world)}
        for m in take(tf_static_reader, 10):
            for tr in m.transforms:
                q = tr.transform.rotation
                static_tf[tr.child_frame_id] = {"parent": tr.header.frame_id,
                                                "q": [q.x, q.y, q.z, q.w]}
        for m in take(rosout, 100):
            logs.append({"level": m.level, "name": m.name, "msg": m.msg})
        for key, r in viewers:
            for m in take(r, 10):
                seen[key] = m
        time.sleep(0.002)
    rtts.sort()
    pct = lambda q: rtts[min(len(rtts) - 1, int(q * len(rtts)))] if rtts else None
    return {"driver": a.driver, "received": received, "rendered": rendered, "dropped": dropped,
            "peak_n": peak, "last": last,
            "steady": [statistics.median(f[i] for f in recent) for i in range(3)] if recent else None, "absolute": state["absolute"], "tool_tf": tool_tf,
            "static_tf": static_tf, "rosout": logs,
            "round_trip_us": {"p50": pct(0.5), "p99": pct(0.99), "max": rtts[-1] if rtts else None,
                              "samples": len(rtts)},
            "viewer": {
                "surface": {"type": seen["surface"].type, "frame": seen["surface"].header.frame_id,
                            "points": len(seen["surface"].points), "colors": len(seen["surface"].colors)}
                if "surface" in seen else None,
                "tool": [{"type": m.type, "frame": m.header.frame_id, "scale": [m.scale.x, m.scale.y, m.scale.z]}
                         for m in seen["tool"].markers] if "tool" in seen else None,
            }}


def listen(a, dp, d):
    """What the driver's consumers get: its poses (in the driver's units and base frame, turned
    back into the world here), its grasper state, and /clock, with arrival times."""
    name = lambda t: topic_name(a.namespace, t)
    # the consumer side asks what the driver offers (reliable, its depth)
    poses = DataReader(dp, Topic(dp, name(d["pose"]), PoseStamped), qos=qos(True, 1000))
    grip = None
    if "grip" in d:
        g_topic, g_type, _ = d["grip"]
        grip = (g_type, DataReader(dp, Topic(dp, name(g_topic), g_type), qos=qos(True, 1000)))
    # rclcpp's ClockQoS: best effort, depth 1
    clock = DataReader(dp, Topic(dp, "rt/clock", Clock), qos=qos(False, 100))
    base, offset = d["base"]
    out_poses, out_grip, out_clock = [], [], []
    start = time.time()
    last_seen = start
    while time.time() - start < a.seconds and (time.time() - last_seen < a.idle or not out_poses):
        now = time.time()
        for m in take(poses, 1000):
            v, q = m.pose.position, m.pose.orientation
            w = mul(base, (v.x / d["units"], v.y / d["units"], v.z / d["units"]))
            out_poses.append([now, w[0] + offset[0], w[1] + offset[1], w[2] + offset[2],
                              q.x, q.y, q.z, q.w, m.header.frame_id])
            last_seen = now
        if grip is not None:
            g_type, r = grip
            for m in take(r, 1000):
                if g_type is OmniButtonEvent:
                    out_grip.append([now, m.grey_button, m.white_button])
                elif g_type is JointState:
                    out_grip.append([now, m.position[0] if len(m.position) else None])
                else:
                    out_grip.append([now, int(m.data)])
        for m in take(clock, 1000):
            out_clock.append([now, m.clock.sec + m.clock.nanosec * 1e-9])
        time.sleep(0.001)
    return {"driver": a.driver, "namespace": a.namespace, "poses": out_poses, "grip": out_grip,
            "clock": out_clock}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("mode", choices=["press", "listen"])
    ap.add_argument("driver", choices=sorted(DRIVERS))
    ap.add_argument("--namespace", default="/")
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--idle", type=float, default=1e9,
                    help="listen: stop this long after the last pose")
    ap.add_argument("--at", type=lambda s: tuple(float(v) for v in s.split(",")), default=(0.04, 0.04))
    ap.add_argument("--depth", type=float, default=0.008)
    ap.add_argument("--viewer", action="store_true",
                    help="also subscribe to the surface and tool markers, as RViz does")
    a = ap.parse_args()
    dp = DomainParticipant(int(os.environ.get("ROS_DOMAIN_ID", "0")))
    d = DRIVERS[a.driver]
    r = press(a, dp, d) if a.mode == "press" else listen(a, dp, d)
    print(json.dumps(r))


if __name__ == "__main__":
    sys.exit(main())
