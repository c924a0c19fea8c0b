#!/usr/bin/env python3
"""Writes a small ROS 2 bag (MCAP) with mcap_ros2.writer.Writer, as a robot recording would.

Usage: write_rosbag.py OUT.mcap MODE [JPEG_FILE]

MODE is "compressed" (sensor_msgs/msg/CompressedImage carrying JPEG_FILE's bytes) or one of
"rgb8", "bgr8", "mono8" (raw sensor_msgs/msg/Image, 64x48, solid colour, padded rows).
Motion (the Rust test recomputes it): a circle of radius R = 2 m at W = 0.2 rad/s, odometry
at 20 Hz for 10 s, camera at 5 Hz with no frames in [4 s, 6 s), /cmd_vel at 10 Hz.
Header stamps start at T0; log times are 5 ms later, so an importer using log times
instead of stamps would be off.
"""
import math
import sys

from mcap_ros2.writer import Writer

T0 = 1_700_000_000 * 1_000_000_000
R, W = 2.0, 0.2
SEP = "=" * 80 + "\n"
TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
VEC3 = "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n"

COMPRESSED = "std_msgs/Header header\nstring format\nuint8[] data\n" + SEP + HEADER + SEP + TIME
IMAGE = ("std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\n"
         "uint32 step\nuint8[] data\n" + SEP + HEADER + SEP + TIME)
TWIST = "Vector3 linear\nVector3 angular\n" + SEP + VEC3
ODOM = ("std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\n"
        "geometry_msgs/TwistWithCovariance twist\n" + SEP + HEADER + SEP + TIME + SEP
        + "MSG: geometry_msgs/PoseWithCovariance\nPose pose\nfloat64[36] covariance\n" + SEP
        + "MSG: geometry_msgs/Pose\nPoint position\nQuaternion orientation\n" + SEP
        + "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n" + SEP
        + "MSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n" + SEP
        + "MSG: geometry_msgs/TwistWithCovariance\nTwist twist\nfloat64[36] covariance\n" + SEP
        + "MSG: geometry_msgs/Twist\nVector3 linear\nVector3 angular\n" + SEP + VEC3)


def header(t_ns, frame):
    return {"stamp": {"sec": t_ns // 1_000_000_000, "nanosec": t_ns % 1_000_000_000}, "frame_id": frame}


def raw_image(mode):
    w, h = 64, 48
    pixel = {"rgb8": [200, 30, 60], "bgr8": [60, 30, 200], "mono8": [128]}[mode]
    row = bytes(pixel * w) + b"\x00" * 4
    return {"height": h, "width": w, "encoding": mode, "is_bigendian": 0,
            "step": len(row), "data": row * h}


def main():
    out, mode = sys.argv[1], sys.argv[2]
    jpeg = open(sys.argv[3], "rb").read() if mode == "compressed" else None
    with open(out, "wb") as f:
        writer = Writer(f)
        s_odom = writer.register_msgdef("nav_msgs/msg/Odometry", ODOM)
        s_twist = writer.register_msgdef("geometry_msgs/msg/Twist", TWIST)
        if mode == "compressed":
            s_cam = writer.register_msgdef("sensor_msgs/msg/CompressedImage", COMPRESSED)
            cam_topic = "/camera/image_raw/compressed"
        else:
            s_cam = writer.register_msgdef("sensor_msgs/msg/Image", IMAGE)
            cam_topic = "/camera/image_raw"
        events = []
        for i in range(201):
            t = i * 50_000_000
            a = W * t / 1e9
            yaw = math.atan2(math.sin(a), math.cos(a))
            msg = {
                "header": header(T0 + t, "odom"),
                "child_frame_id": "base_link",
                "pose": {"pose": {"position": {"x": R * math.sin(a), "y": R * (1 - math.cos(a)), "z": 0.0},
                                  "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}},
                         "covariance": [0.0] * 36},
                "twist": {"twist": {"linear": {"x": R * W, "y": 0.0, "z": 0.0}, "angular": {"x": 0.0, "y": 0.0, "z": W}},
                          "covariance": [0.0] * 36},
            }
            events.append((t, "/odom", s_odom, msg))
        for i in range(101):
            t = i * 100_000_000
            msg = {"linear": {"x": R * W, "y": 0.0, "z": 0.0}, "angular": {"x": 0.0, "y": 0.0, "z": W}}
            events.append((t, "/cmd_vel", s_twist, msg))
        for i in range(50):
            t = i * 200_000_000
            if 4_000_000_000 <= t < 6_000_000_000:
                continue
            if mode == "compressed":
                msg = {"header": header(T0 + t, "camera"), "format": "jpeg", "data": jpeg}
            else:
                msg = dict(raw_image(mode), header=header(T0 + t, "camera"))
            events.append((t, cam_topic, s_cam, msg))
        events.sort(key=lambda e: e[0])
        for seq, (t, topic, schema, msg) in enumerate(events):
            writer.write_message(topic, schema, msg, log_time=T0 + t + 5_000_000, sequence=seq)
        writer.finish()
    print(f"write_rosbag.py: wrote {len(events)} messages ({mode})")


if __name__ == "__main__":
    main()
