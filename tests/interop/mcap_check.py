#!/usr/bin/env python3
"""Independent readers and writers of incise's bags (PyPI `mcap` + `mcap-ros2-support`, and
`rosbags`), for nodes/cli/tests/bag.rs.

    mcap_check.py read BAG      # JSON: per topic the count each reader decoded, and fields
    mcap_check.py write OUT     # an MCAP written by mcap-ros2-support (PoseStamped, 50 msgs)
    mcap_check.py write-rosbags DIR   # a rosbag2 folder with an MCAP, by rosbags (WrenchStamped)
    mcap_check.py viz BAG       # JSON: the viewers' channels as both readers decode them: the tf
                                # tree, header stamps against log times, markers
"""
import json, sys


def read(path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    out = {"mcap": {}, "rosbags": {}, "first": {}}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        out["profile"] = header.profile
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            t = channel.topic
            out["mcap"][t] = out["mcap"].get(t, 0) + 1
            if t not in out["first"]:
                if t == "/incise/tool/pose":
                    out["first"][t] = {"seq": decoded.seq, "position": list(decoded.position)}
                elif t == "/incise/tool/wrench":
                    out["first"][t] = {"seq": decoded.seq, "force": list(decoded.force)}
                elif t == "/incise/sim/contact":
                    out["first"][t] = {"seq": decoded.seq, "n_contacts": decoded.n_contacts,
                                       "contacts": len(decoded.contacts), "stiffness": len(decoded.stiffness)}
                elif t == "/incise/sim/surface":
                    out["first"][t] = {"seq": decoded.seq, "triangles": len(decoded.triangles),
                                       "vertices": len(decoded.triangles[0].vertices) if decoded.triangles else 0}
    # rosbags: types from the bag's own ros2msg schemas
    from pathlib import Path
    from rosbags.highlevel import AnyReader
    with AnyReader([Path(path)]) as r:
        for conn, ts, raw in r.messages():
            m = r.deserialize(raw, conn.msgtype)
            out["rosbags"][conn.topic] = out["rosbags"].get(conn.topic, 0) + 1
    print(json.dumps(out))


def write(path):
    from mcap_ros2.writer import Writer
    schema_text = (
        "std_msgs/Header header\ngeometry_msgs/Pose pose\n"
        + "=" * 80 + "\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
        + "=" * 80 + "\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
        + "=" * 80 + "\nMSG: geometry_msgs/Pose\nPoint position\nQuaternion orientation\n"
        + "=" * 80 + "\nMSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n"
        + "=" * 80 + "\nMSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n"
    )
    with open(path, "wb") as f:
        w = Writer(f)
        schema = w.register_msgdef("geometry_msgs/msg/PoseStamped", schema_text)
        for i in range(50):
            t = 1_700_000_000_000_000_000 + i * 1_000_000
            w.write_message(topic="/device/pose", schema=schema, message={
                "header": {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}, "frame_id": "world"},
                "pose": {"position": {"x": 0.01 * i, "y": 0.0, "z": 0.1},
                         "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}},
                log_time=t, publish_time=t)
        w.finish()


def write_rosbags(path):
    """A rosbag2 folder (metadata.yaml + MCAP) written by rosbags: 30 WrenchStamped."""
    from pathlib import Path
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS2_HUMBLE)
    t = ts.types
    W, H, T = t["geometry_msgs/msg/WrenchStamped"], t["std_msgs/msg/Header"], t["builtin_interfaces/msg/Time"]
    Wr, V = t["geometry_msgs/msg/Wrench"], t["geometry_msgs/msg/Vector3"]
    with Writer(Path(path), version=8, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/device/wrench", W.__msgtype__, typestore=ts)
        for i in range(30):
            m = W(header=H(stamp=T(sec=1, nanosec=i), frame_id="world"),
                  wrench=Wr(force=V(x=0.1 * i, y=0.0, z=0.0), torque=V(x=0.0, y=0.0, z=0.0)))
            w.write(c, 1_000_000_000 + i * 1_000_000, ts.serialize_cdr(m, W.__msgtype__))


def stamp_ns(h):
    return h.stamp.sec * 10**9 + h.stamp.nanosec


def viz(path):
    """The standard channels a viewer uses, decoded by mcap-ros2-support (its schemas from the
    bag) and by rosbags with its own ROS 2 Humble type store (not the bag's schemas): per topic
    the count, whether header stamps increase (per frame) and their largest distance from the
    log time; the tf tree's edges; the markers' types and point counts."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from pathlib import Path
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    out = {"mcap": {}, "rosbags": {}, "edges": [], "monotonic": {}, "max_stamp_lag_ns": {},
           "min_stamp_ns": None, "markers": {}, "metadata": {}, "wrench_frames": []}
    last = {}
    def note(topic, frame, stamp, log):
        key = topic + "|" + frame
        ok = out["monotonic"].get(topic, True) and stamp >= last.get(key, 0)
        out["monotonic"][topic] = ok
        last[key] = stamp
        lag = abs(log - stamp)
        out["max_stamp_lag_ns"][topic] = max(out["max_stamp_lag_ns"].get(topic, 0), lag)
        out["min_stamp_ns"] = stamp if out["min_stamp_ns"] is None else min(out["min_stamp_ns"], stamp)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for rec in reader.iter_metadata():
            out["metadata"][rec.name] = dict(rec.metadata)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, m in reader.iter_decoded_messages():
            t = channel.topic
            if t == "/tf":
                for tr in m.transforms:
                    e = [tr.header.frame_id, tr.child_frame_id]
                    if e not in out["edges"]:
                        out["edges"].append(e)
                    note(t, tr.child_frame_id, stamp_ns(tr.header), message.log_time)
            elif t.startswith("/incise/viz/"):
                ms = [m] if schema.name == "visualization_msgs/msg/Marker" else list(m.markers)
                for k in ms:
                    note(t, k.header.frame_id + "|" + k.ns + str(k.id), stamp_ns(k.header), message.log_time)
                d = out["markers"].setdefault(t, {"types": [], "points": 0, "frames": []})
                for k in ms:
                    if k.type not in d["types"]:
                        d["types"].append(k.type)
                    if k.header.frame_id not in d["frames"]:
                        d["frames"].append(k.header.frame_id)
                    d["points"] = max(d["points"], len(k.points))
            elif schema.name == "geometry_msgs/msg/WrenchStamped":
                note(t, m.header.frame_id, stamp_ns(m.header), message.log_time)
                if m.header.frame_id not in out["wrench_frames"]:
                    out["wrench_frames"].append(m.header.frame_id)
            else:
                continue
            out["mcap"][t] = out["mcap"].get(t, 0) + 1
    store = get_typestore(Stores.ROS2_HUMBLE)
    wanted = {"tf2_msgs/msg/TFMessage", "visualization_msgs/msg/Marker",
              "visualization_msgs/msg/MarkerArray", "geometry_msgs/msg/WrenchStamped"}
    with AnyReader([Path(path)], default_typestore=store) as r:
        conns = [c for c in r.connections if c.msgtype in wanted]
        for conn, ts, raw in r.messages(connections=conns):
            store.deserialize_cdr(raw, conn.msgtype)
            out["rosbags"][conn.topic] = out["rosbags"].get(conn.topic, 0) + 1
    print(json.dumps(out))


if __name__ == "__main__":
    {"read": read, "write": write, "write-rosbags": write_rosbags, "viz": viz}[sys.argv[1]](sys.argv[2])
