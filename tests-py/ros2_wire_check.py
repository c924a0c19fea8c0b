#!/usr/bin/env python3
"""Independent oracle for the rmw_zenoh wire format (ROS 2 Jazzy/Kilted rmw_zenoh_cpp).

Nothing here is taken from navifleet's Rust code: type hashes and CDR come from rosbags
(Jazzy type store), attachments from zenoh's own serializer (zenoh.ext), GIDs from xxhash.

Usage:
  ros2_wire_check.py hashes
      JSON object {type_name: "RIHS01_<64 hex>"} for the message types the robot agent uses
      (rosbags get_typestore(Stores.ROS2_JAZZY).hash_rihs01).
  ros2_wire_check.py cdr  < JSON lines {"type": "pkg/msg/Type", "hex": "<CDR bytes>"}
      For each line, deserialises the bytes with rosbags (typestore.deserialize_cdr, which
      checks the encapsulation header) and prints it back
      as one JSON line: nested dicts, byte/number arrays as lists; or {"error": "..."}.
      Also refuses an encapsulation header other than 00 01 00 00 (CDR little endian, what
      rmw_zenoh's fastcdr DDS_CDR writes on x86/arm) and any length other than the one the
      decoded message re-serialises to (trailing or padding bytes). Padding *contents* are
      not compared: fastcdr does not zero them.
  ros2_wire_check.py attachment HEX
      Decodes an rmw_zenoh attachment (zenoh-ext serialisation of int64 sequence_number,
      int64 source_timestamp, [u8;16] source GID as a length-prefixed sequence; see
      rmw_zenoh_cpp/src/detail/attachment_helpers.cpp) with zenoh.ext.z_deserialize and prints
      {"sequence_number":..,"source_timestamp":..,"gid_hex":..}; or {"error": ...} (exit 1).
      Trailing bytes are an error (z_deserialize ignores them, so the value is re-serialised
      and compared).
  ros2_wire_check.py gid KEYEXPR
      Prints the 32-hex-digit GID of a liveliness key expression: XXH3-128 (seed 0) of the
      string, low64 little-endian then high64 little-endian
      (rmw_zenoh_cpp/src/detail/liveliness_utils.cpp, Entity::Entity).

Packages: eclipse-zenoh==1.10.2 rosbags==0.11.9 xxhash==4.1.0 numpy (tested with Python 3.11.7).
"""
import json
import sys

HASH_TYPES = [
    "std_msgs/msg/Bool",
    "std_msgs/msg/Header",
    "std_msgs/msg/String",
    "builtin_interfaces/msg/Time",
    "geometry_msgs/msg/Twist",
    "geometry_msgs/msg/Vector3",
    "geometry_msgs/msg/Point",
    "geometry_msgs/msg/Quaternion",
    "geometry_msgs/msg/Pose",
    "geometry_msgs/msg/PoseWithCovariance",
    "geometry_msgs/msg/TwistWithCovariance",
    "nav_msgs/msg/Odometry",
    "sensor_msgs/msg/Image",
    "sensor_msgs/msg/CompressedImage",
    "sensor_msgs/msg/CameraInfo",
    "sensor_msgs/msg/RegionOfInterest",
    "geometry_msgs/msg/Transform",
    "geometry_msgs/msg/TransformStamped",
    "geometry_msgs/msg/PoseStamped",
    "tf2_msgs/msg/TFMessage",
    "nav_msgs/msg/Path",
]

CDR_LE_HEADER = b"\x00\x01\x00\x00"


def typestore():
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS2_JAZZY)


def to_jsonable(value):
    """A rosbags message (dataclass) as nested dicts; numpy arrays and bytes as lists."""
    import numpy as np
    if hasattr(value, "__dataclass_fields__"):
        return {name: to_jsonable(getattr(value, name))
                for name in value.__dataclass_fields__ if name != "__msgtype__"}
    if isinstance(value, np.ndarray):
        return [to_jsonable(v) for v in value.tolist()]
    if isinstance(value, (bytes, bytearray, memoryview)):
        return list(bytes(value))
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def decode_cdr(ts, type_name, raw):
    raw = bytes(raw)
    if len(raw) < 4:
        raise ValueError(f"payload of {len(raw)} bytes has no encapsulation header")
    if raw[:4] != CDR_LE_HEADER:
        raise ValueError(f"encapsulation header {raw[:4].hex()} is not 00010000 (CDR_LE)")
    if type_name not in ts.types:
        raise ValueError(f"unknown type {type_name}")
    msg = ts.deserialize_cdr(raw, type_name)
    # rosbags tolerates up to 3 bytes of trailing padding; rmw_zenoh sends exactly
    # fastcdr's serialized length, so any extra byte is an error here.
    expected = len(ts.serialize_cdr(msg, type_name))
    if len(raw) != expected:
        raise ValueError(f"{len(raw)} bytes where the message serialises to {expected}")
    return msg


def gid_of(keyexpr):
    import xxhash
    return xxhash.xxh3_128_intdigest(keyexpr.encode("utf-8"), seed=0).to_bytes(16, "little")


def decode_attachment(raw):
    """(sequence_number, source_timestamp, gid bytes) from rmw_zenoh attachment bytes."""
    import zenoh
    from zenoh import ext
    raw = bytes(raw)
    seq, stamp, gid = ext.z_deserialize(tuple[ext.Int64, ext.Int64, bytes], zenoh.ZBytes(raw))
    if len(gid) != 16:
        raise ValueError(f"GID of {len(gid)} bytes, expected 16")
    again = ext.z_serialize((ext.Int64(seq), ext.Int64(stamp), bytes(gid))).to_bytes()
    if again != raw:
        raise ValueError(f"attachment of {len(raw)} bytes is not the canonical {len(again)}-byte encoding")
    return int(seq), int(stamp), bytes(gid)


def main(argv):
    if len(argv) < 2 or argv[1] in ("-h", "--help"):
        print(__doc__)
        return 0 if len(argv) >= 2 else 2
    cmd = argv[1]
    if cmd == "hashes":
        ts = typestore()
        print(json.dumps({t: ts.hash_rihs01(t) for t in HASH_TYPES}, indent=1, sort_keys=True))
        return 0
    if cmd == "cdr":
        ts = typestore()
        for line in sys.stdin:
            line = line.strip()
            if not line:
                continue
            try:
                req = json.loads(line)
                msg = decode_cdr(ts, req["type"], bytes.fromhex(req["hex"]))
                out = to_jsonable(msg)
            except Exception as e:  # noqa: BLE001 - report every decode failure as data
                out = {"error": f"{type(e).__name__}: {e}"}
            print(json.dumps(out), flush=True)
        return 0
    if cmd == "attachment" and len(argv) == 3:
        try:
            seq, stamp, gid = decode_attachment(bytes.fromhex(argv[2]))
        except Exception as e:  # noqa: BLE001
            print(json.dumps({"error": f"{type(e).__name__}: {e}"}))
            return 1
        print(json.dumps({"sequence_number": seq, "source_timestamp": stamp, "gid_hex": gid.hex()}))
        return 0
    if cmd == "gid" and len(argv) == 3:
        print(gid_of(argv[2]).hex())
        return 0
    print(__doc__, file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv))
