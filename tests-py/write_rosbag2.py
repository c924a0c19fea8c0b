#!/usr/bin/env python3
"""Writes a rosbag2 bag folder (metadata.yaml + storage files) with the rosbags library.

Usage: write_rosbag2.py OUT_DIR STORAGE LAYOUT CAMERA [JPEG_FILE]

STORAGE is "sqlite3" or "mcap" (rosbags' StoragePlugin). LAYOUT is "single" (one storage
file, as rosbags writes it) or "split" (two storage files, like `ros2 bag record
--max-bag-duration`: rosbags cannot split, so two bags are written, one with the messages
logged before 3 s and one with the rest, and their files are moved into OUT_DIR under one
metadata.yaml composed here, listing `<name>_0.<ext>` and `<name>_1.<ext>`). CAMERA is
"compressed" (sensor_msgs/msg/CompressedImage carrying JPEG_FILE's bytes) or "rgb8" (raw
sensor_msgs/msg/Image, 64x48, solid colour, rows padded by 4 bytes).

Motion (the same as write_rosbag.py; the Rust test recomputes it): a circle of radius
R = 2 m at W = 0.2 rad/s, odometry at 20 Hz for 10 s, camera at 5 Hz with no frames in
[4 s, 6 s), /cmd_vel at 10 Hz. Header stamps start at T0; log times (the storage's
timestamps) are 5 ms later, so an importer using log times instead of stamps would be off.
"""
import math
import shutil
import sys
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
from ruamel.yaml import YAML

T0 = 1_700_000_000 * 1_000_000_000
R, W = 2.0, 0.2
SPLIT_AT = 3_000_000_000
TS = get_typestore(Stores.ROS2_HUMBLE)
T = TS.types
COMPRESSED = "sensor_msgs/msg/CompressedImage"
IMAGE = "sensor_msgs/msg/Image"
ODOM = "nav_msgs/msg/Odometry"
TWIST = "geometry_msgs/msg/Twist"


def header(t_ns, frame):
    stamp = T["builtin_interfaces/msg/Time"](sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000)
    return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)


def vec3(x, y, z):
    return T["geometry_msgs/msg/Vector3"](x=x, y=y, z=z)


def twist(v, w):
    return T[TWIST](linear=vec3(v, 0.0, 0.0), angular=vec3(0.0, 0.0, w))


def odometry(t):
    a = W * t / 1e9
    yaw = math.atan2(math.sin(a), math.cos(a))
    pose = T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=R * math.sin(a), y=R * (1 - math.cos(a)), z=0.0),
        orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)),
    )
    return T[ODOM](
        header=header(T0 + t, "odom"),
        child_frame_id="base_link",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist(R * W, W), covariance=np.zeros(36)),
    )


def image(t, camera, jpeg):
    if camera == "compressed":
        return T[COMPRESSED](header=header(T0 + t, "camera"), format="jpeg", data=np.frombuffer(jpeg, np.uint8))
    w, h = 64, 48
    row = bytes([200, 30, 60] * w) + b"\x00" * 4
    return T[IMAGE](header=header(T0 + t, "camera"), height=h, width=w, encoding="rgb8", is_bigendian=0,
                    step=len(row), data=np.frombuffer(row * h, np.uint8))


def events(camera, jpeg):
    cam_type = COMPRESSED if camera == "compressed" else IMAGE
    cam_topic = "/camera/image_raw/compressed" if camera == "compressed" else "/camera/image_raw"
    out = []
    for i in range(201):
        t = i * 50_000_000
        out.append((t, "/odom", ODOM, odometry(t)))
    for i in range(101):
        t = i * 100_000_000
        out.append((t, "/cmd_vel", TWIST, twist(R * W, W)))
    for i in range(50):
        t = i * 200_000_000
        if not 4_000_000_000 <= t < 6_000_000_000:
            out.append((t, cam_topic, cam_type, image(t, camera, jpeg)))
    out.sort(key=lambda e: e[0])
    return out


def write_bag(path, storage, evs):
    plugin = StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        conns = {}
        for t, topic, msgtype, msg in evs:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=TS)
            writer.write(conns[topic], T0 + t + 5_000_000, TS.serialize_cdr(msg, msgtype))


def compose_split(out, storage, evs):
    """Two bags, their storage files moved into `out` under one metadata.yaml."""
    ext = "db3" if storage == "sqlite3" else "mcap"
    parts = out.with_name(out.name + ".parts")
    halves = [[e for e in evs if e[0] < SPLIT_AT], [e for e in evs if e[0] >= SPLIT_AT]]
    yaml = YAML(typ="safe")
    yaml.default_flow_style = False
    infos = []
    out.mkdir()
    for k, half in enumerate(halves):
        part = parts / f"part{k}"
        write_bag(part, storage, half)
        info = yaml.load((part / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        (part / info["relative_file_paths"][0]).rename(out / f"{out.name}_{k}.{ext}")
        infos.append(info)
    shutil.rmtree(parts)
    first, last = infos
    start = first["starting_time"]["nanoseconds_since_epoch"]
    end = last["starting_time"]["nanoseconds_since_epoch"] + last["duration"]["nanoseconds"]
    counts = {}
    for info in infos:
        for entry in info["topics_with_message_count"]:
            name = entry["topic_metadata"]["name"]
            if name in counts:
                counts[name]["message_count"] += entry["message_count"]
            else:
                counts[name] = entry
    names = [f"{out.name}_{k}.{ext}" for k in range(2)]
    merged = dict(first)
    merged.update({
        "relative_file_paths": names,
        "duration": {"nanoseconds": end - start},
        "message_count": sum(i["message_count"] for i in infos),
        "topics_with_message_count": list(counts.values()),
        "files": [dict(info["files"][0], path=name) for info, name in zip(infos, names)],
    })
    with (out / "metadata.yaml").open("w") as f:
        yaml.dump({"rosbag2_bagfile_information": merged}, f)


def main():
    out, storage, layout, camera = Path(sys.argv[1]), sys.argv[2], sys.argv[3], sys.argv[4]
    assert storage in ("sqlite3", "mcap") and layout in ("single", "split") and camera in ("compressed", "rgb8")
    jpeg = Path(sys.argv[5]).read_bytes() if camera == "compressed" else None
    evs = events(camera, jpeg)
    if layout == "single":
        write_bag(out, storage, evs)
    else:
        compose_split(out, storage, evs)
    files = sorted(p.name for p in out.iterdir())
    print(f"write_rosbag2.py: wrote {len(evs)} messages ({storage}, {layout}, {camera}): {files}")


if __name__ == "__main__":
    main()
