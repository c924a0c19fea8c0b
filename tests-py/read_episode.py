#!/usr/bin/env python3
"""Reads a navifleet episode with the reference Python MCAP stack and checks it.

Usage: read_episode.py EPISODE.mcap EXPECTED.json

EXPECTED.json is the sidecar the Rust test writes (meta map + per-frame values). Every
message is decoded with mcap_ros2's DecoderFactory, i.e. from the ros2msg schema text stored
in the file, so this proves the file is readable by ROS 2 tooling without navifleet.
Exits non-zero with a message on the first mismatch.
"""
import hashlib
import json
import math
import sys

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

EXPECTED_TYPES = {
    "/camera/image/compressed": "sensor_msgs/msg/CompressedImage",
    "/odom": "nav_msgs/msg/Odometry",
    "/cmd_vel": "geometry_msgs/msg/Twist",
    "/navifleet/policy_step": "navifleet_msgs/msg/PolicyStep",
    "/tf": "tf2_msgs/msg/TFMessage",
    "/camera/camera_info": "sensor_msgs/msg/CameraInfo",
    "/navifleet/waypoints": "nav_msgs/msg/Path",
}


def fail(msg):
    print(f"read_episode.py: FAIL: {msg}", file=sys.stderr)
    sys.exit(1)


def check(cond, msg):
    if not cond:
        fail(msg)


def close(a, b, tol=1e-9):
    return math.isclose(a, b, rel_tol=tol, abs_tol=tol)


def stamp_ns(header):
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def yaw_of(q):
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def main():
    if len(sys.argv) != 3:
        fail("usage: read_episode.py EPISODE.mcap EXPECTED.json")
    path, sidecar = sys.argv[1], sys.argv[2]
    with open(sidecar) as f:
        exp = json.load(f)
    frames = exp["frames"]
    by_stamp = {fr["stamp_ns"]: fr for fr in frames}

    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        check(header.profile == "ros2", f"profile {header.profile!r}")
        summary = reader.get_summary()
        check(summary is not None, "no summary section")
        for ch in summary.channels.values():
            sc = summary.schemas[ch.schema_id]
            check(ch.topic in EXPECTED_TYPES, f"unexpected topic {ch.topic}")
            check(ch.message_encoding == "cdr", f"{ch.topic} encoding {ch.message_encoding}")
            check(sc.encoding == "ros2msg", f"{ch.topic} schema encoding {sc.encoding}")
            check(sc.name == EXPECTED_TYPES[ch.topic], f"{ch.topic} schema {sc.name}")
            qos = ch.metadata.get("offered_qos_profiles", "")
            check(qos.startswith("- history: ") and "avoid_ros_namespace_conventions" in qos,
                  f"{ch.topic} offered_qos_profiles {qos!r}")
        topics = {ch.topic for ch in summary.channels.values()}
        check(topics == set(exp["topics"]), f"topics {sorted(topics)} != {sorted(exp['topics'])}")
        check(len(summary.chunk_indexes) > 0, "no chunks")
        for ci in summary.chunk_indexes:
            check(ci.compression == "zstd", f"chunk compression {ci.compression!r}")

        metas = [m for m in reader.iter_metadata() if m.name == "navifleet.episode"]
        check(len(metas) >= 1, "no navifleet.episode metadata")
        check(metas[-1].metadata == exp["meta"], f"meta {metas[-1].metadata} != {exp['meta']}")

        counts = {t: 0 for t in EXPECTED_TYPES}
        for schema, channel, message, msg in reader.iter_decoded_messages():
            fr = by_stamp.get(message.log_time)
            check(fr is not None, f"{channel.topic}: log time {message.log_time} not expected")
            counts[channel.topic] += 1
            t = channel.topic
            if t == "/camera/image/compressed":
                check(stamp_ns(msg.header) == fr["stamp_ns"], "camera stamp")
                check(msg.header.frame_id == "camera", "camera frame_id")
                check(msg.format == "jpeg", f"format {msg.format}")
                data = bytes(msg.data)
                check(data[:2] == b"\xff\xd8" and data[-2:] == b"\xff\xd9", "not a complete JPEG")
                check(len(data) == fr["jpeg_len"], "jpeg length")
                check(hashlib.sha256(data).hexdigest() == fr["jpeg_sha256"], "jpeg sha256")
            elif t == "/odom":
                o = fr["odom"]
                check(stamp_ns(msg.header) == fr["stamp_ns"], "odom stamp")
                check(msg.header.frame_id == "odom" and msg.child_frame_id == "base_link", "odom frames")
                p = msg.pose.pose
                check(close(p.position.x, o["x"]) and close(p.position.y, o["y"]), "odom position")
                check(abs(math.remainder(yaw_of(p.orientation) - o["yaw"], 2 * math.pi)) < 1e-9, "odom yaw")
                check(len(msg.pose.covariance) == 36 and len(msg.twist.covariance) == 36, "covariance length")
                check(close(msg.twist.twist.linear.x, o["linear_x"]), "odom linear.x")
                check(close(msg.twist.twist.angular.z, o["angular_z"]), "odom angular.z")
            elif t == "/cmd_vel":
                c = fr["cmd"]
                check(c is not None, "unexpected cmd")
                check(close(msg.linear.x, c["linear_x"]) and close(msg.angular.z, c["angular_z"]), "cmd values")
            elif t == "/tf":
                o = fr["odom"]
                check(len(msg.transforms) == 1, "one transform per tick")
                tr = msg.transforms[0]
                check(stamp_ns(tr.header) == fr["stamp_ns"], "tf stamp")
                check(tr.header.frame_id == "odom" and tr.child_frame_id == "base_link", "tf frames")
                check(close(tr.transform.translation.x, o["x"]) and close(tr.transform.translation.y, o["y"]), "tf translation")
                check(abs(math.remainder(yaw_of(tr.transform.rotation) - o["yaw"], 2 * math.pi)) < 1e-9, "tf yaw")
            elif t == "/camera/camera_info":
                check(stamp_ns(msg.header) == fr["stamp_ns"] and msg.header.frame_id == "camera", "camera_info header")
                check((msg.width, msg.height) == (exp["width"], exp["height"]), f"camera_info size {msg.width}x{msg.height}")
                check(len(msg.k) == 9 and len(msg.r) == 9 and len(msg.p) == 12, "camera_info matrices")
            elif t == "/navifleet/waypoints":
                p = fr["policy"]
                check(p is not None, "unexpected waypoints")
                check(msg.header.frame_id == "base_link", "path frame")
                check(len(msg.poses) == len(p["waypoints"]), "path length")
                for pose, wp in zip(msg.poses, p["waypoints"]):
                    check(close(pose.pose.position.x, wp[0], 1e-6) and close(pose.pose.position.y, wp[1], 1e-6), "path pose")
            elif t == "/navifleet/policy_step":
                p = fr["policy"]
                check(p is not None, "unexpected policy step")
                check(stamp_ns(msg.header) == fr["stamp_ns"], "policy stamp")
                check(msg.checkpoint_id == p["checkpoint_id"], "checkpoint id")
                flat = [v for wp in p["waypoints"] for v in wp]
                check(len(msg.waypoints) == len(flat), "waypoint count")
                check(all(close(a, b, 1e-6) for a, b in zip(msg.waypoints, flat)), "waypoints")
                check(close(msg.latency_ms, p["latency_ms"], 1e-6), "latency")
                check(msg.intervention == p["intervention"], "intervention")
                check(msg.source == p["source"], "source")
        n = len(frames)
        check(counts["/camera/image/compressed"] == n, f"camera count {counts}")
        check(counts["/odom"] == n, f"odom count {counts}")
        check(counts["/cmd_vel"] == sum(fr["cmd"] is not None for fr in frames), "cmd count")
        check(counts["/navifleet/policy_step"] == sum(fr["policy"] is not None for fr in frames), "policy count")
        check(counts["/tf"] == n and counts["/camera/camera_info"] == n, f"tf/camera_info count {counts}")
        check(counts["/navifleet/waypoints"] == counts["/navifleet/policy_step"], f"waypoints count {counts}")
    print(f"read_episode.py: OK {n} frames, {sum(counts.values())} messages decoded")


if __name__ == "__main__":
    main()
