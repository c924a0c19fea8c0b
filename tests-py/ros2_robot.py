#!/usr/bin/env python3
"""An emulated ROS 2 robot speaking rmw_zenoh's wire format, for interop tests of the robot agent.

This plays the part of a ROS 2 robot (base driver + camera driver + a teleop/e-stop panel) as seen
through `rmw_zenohd`: a Zenoh session in router mode that the agent connects to as a peer. It is an
independent implementation of the wire format, written from rmw_zenoh's sources, not from
navifleet's Rust code: Zenoh itself from eclipse-zenoh (zenoh-python), CDR and RIHS01 type hashes
from rosbags (Jazzy type store), GIDs from xxhash's XXH3-128, JPEG from Pillow.

Wire format (ROS 2 Jazzy/Kilted rmw_zenoh_cpp, zenoh 1.x), from github.com/ros2/rmw_zenoh:
  * rmw_zenoh_cpp/src/detail/liveliness_utils.cpp @3411fdec149fe0c932f24d4d79ef908eb81d7482
      - TopicInfo::TopicInfo: data key expression "<domain>/<topic without one leading and one
        trailing slash>/<type>/<type hash>";
      - Entity::Entity: liveliness token "@ros2_lv/<domain>/<zid>/<nid>/<id>/<NN|MP|MS|SS|SC>/
        <enclave>/<namespace>/<node>[/<topic>/<type>/<hash>/<qos>]", every "/" inside a component
        replaced by "%" (mangle_name); GID = XXH3-128 of that string, low64 then high64, each in
        host (little-endian) order;
      - qos_to_keyexpr / keyexpr_to_qos: "<rel>:<dur>:<hist>,<depth>:<deadline s>,<ns>:
        <lifespan s>,<ns>:<liveliness>,<lease s>,<ns>", a field equal to rmw_zenoh's default
        left empty;
      - Entity::make(keyexpr): a token has >= 9 non-empty components, a non-node token 13.
  * rmw_zenoh_cpp/src/detail/qos.cpp @1322545421bb9f937c9e91bb0d1edceb2d52186f: the defaults
    (KEEP_LAST, depth 42, RELIABLE, VOLATILE, infinite deadline/lifespan/lease, AUTOMATIC).
  * rmw_zenoh_cpp/src/detail/attachment_helpers.cpp @534747dca92adf15e1b1b975123037ca278db5ba:
    attachment = zenoh::ext::Serializer of int64 sequence_number, int64 source_timestamp,
    std::array<uint8_t,16> GID; zenoh-cpp's serialization.hxx writes a std::array as a sequence
    (LEB128 length 16, then the bytes).
  * rmw_zenoh_cpp/src/detail/rmw_publisher_data.cpp @3e19ec730c529035a648aec80c0ae0a056943b8c:
    sequence numbers start at 1 and grow by 1 per publication; source_timestamp is system time
    in ns; the payload is fastcdr DDS_CDR output with its encapsulation header
    (type_support.cpp @81d0361250d04946918c2acb2ab1f4a6288d059d: serialize_encapsulation), i.e.
    00 01 00 00 then little-endian CDR; the type hash is rosidl_stringify_type_hash ("RIHS01_").
  * rmw_zenoh_cpp/src/detail/type_support_common.cpp: type name "<pkg>::msg::dds_::<Type>_".
  * rmw_zenoh_cpp/src/detail/rmw_node_data.cpp @3411fdec...: a node token uses the node id as both
    nid and id; publisher/subscription tokens carry their node's id as nid
    (graph_cache.cpp matches entities to nodes by zid and nid).

What it does (see --help): publishes odometry (20 Hz) and a synthetic pose-dependent camera,
subscribes to <ns>/cmd_vel and drives a unicycle with it, optionally runs scripted teleop,
e-stop and camera-stop phases (times counted from the first cmd_vel sample), checks everything the
agent sends (key expressions, CDR, attachments, sequence numbers, timestamps, GIDs, liveliness
tokens, phase behaviour), and writes a JSON report on SIGTERM/SIGINT or after --duration:
  {"ok", "failures", "cmd_vel_samples", "tokens", "checks", "robot", ...}
Exit status 0 when ok, 1 when not, 2 when it could not start. Prints "ready <zid>" on stdout once
its session is open and its publishers and tokens are declared.

Packages: eclipse-zenoh==1.10.2 rosbags==0.11.9 xxhash==4.1.0 pillow==13.0.0 numpy
(tested with Python 3.11.7).
"""
import argparse
import io
import json
import math
import os
import re
import signal
import sys
import threading
import time

ADMIN_SPACE = "@ros2_lv"
ENTITY_KINDS = ("NN", "MP", "MS", "SS", "SC")
# rmw/types.h enum values, as keyexpr_to_qos's str_to_qos_* maps accept them.
QOS_RELIABILITY = {"0": "system_default", "1": "reliable", "2": "best_effort", "3": "unknown"}
QOS_DURABILITY = {"0": "system_default", "1": "transient_local", "2": "volatile", "3": "unknown"}
QOS_HISTORY = {"0": "system_default", "1": "keep_last", "2": "keep_all", "3": "unknown"}
QOS_LIVELINESS = {"0": "system_default", "1": "automatic", "3": "manual_by_topic",
                  "4": "unknown", "5": "best_available"}
# rmw_zenoh's default profile (qos.cpp); RMW_DURATION_INFINITE = {9223372036, 854775807}.
INF_S, INF_NS = 9223372036, 854775807
QOS_DEFAULT = {"reliability": "reliable", "durability": "volatile", "history": "keep_last",
               "depth": 42, "deadline": [INF_S, INF_NS], "lifespan": [INF_S, INF_NS],
               "liveliness": "automatic", "lease": [INF_S, INF_NS]}
RIHS_RE = re.compile(r"^RIHS01_[0-9a-f]{64}$")
HEX_RE = re.compile(r"^[0-9a-f]{1,32}$")
DEC_RE = re.compile(r"^[0-9]+$")
MAX_FAILURES = 300


# ---------------------------------------------------------------------------------------------
# rmw_zenoh naming, from liveliness_utils.cpp / type_support_common.cpp
# ---------------------------------------------------------------------------------------------
def strip_slashes(name):
    """TopicInfo's strip_slashes: drop one leading and one trailing '/'."""
    if name.startswith("/"):
        name = name[1:]
    if name.endswith("/"):
        name = name[:-1]
    return name


def mangle(name):
    return name.replace("/", "%")


def demangle(name):
    return name.replace("%", "/")


def dds_type_name(ros_type):
    """'geometry_msgs/msg/Twist' -> 'geometry_msgs::msg::dds_::Twist_'."""
    pkg, kind, name = ros_type.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def topic_keyexpr(domain, topic, ros_type, type_hash):
    return f"{domain}/{strip_slashes(topic)}/{dds_type_name(ros_type)}/{type_hash}"


def qos_to_keyexpr(qos):
    """liveliness_utils.cpp qos_to_keyexpr, for a profile given as a dict like QOS_DEFAULT."""
    rev = lambda table, v: next(k for k, name in table.items() if name == v)  # noqa: E731
    d = QOS_DEFAULT

    def f(key, text):
        return "" if qos[key] == d[key] else text

    def dur(key, i):
        return "" if qos[key][i] == d[key][i] else str(qos[key][i])

    return (f("reliability", rev(QOS_RELIABILITY, qos["reliability"])) + ":"
            + f("durability", rev(QOS_DURABILITY, qos["durability"])) + ":"
            + f("history", rev(QOS_HISTORY, qos["history"])) + "," + f("depth", str(qos["depth"])) + ":"
            + dur("deadline", 0) + "," + dur("deadline", 1) + ":"
            + dur("lifespan", 0) + "," + dur("lifespan", 1) + ":"
            + f("liveliness", rev(QOS_LIVELINESS, qos["liveliness"])) + ","
            + dur("lease", 0) + "," + dur("lease", 1))


def keyexpr_to_qos(text):
    """liveliness_utils.cpp keyexpr_to_qos; raises ValueError where it returns nullopt.

    Slightly stricter than rmw_zenoh: exactly 6 ':' parts and 2/2/2/3 ',' parts (rmw_zenoh
    accepts more), numbers as plain decimal digits (strtoul would also take '+', '-', spaces).
    """
    parts = text.split(":")
    if len(parts) != 6:
        raise ValueError(f"QoS '{text}' has {len(parts)} ':'-separated parts, expected 6")
    hist, deadline, lifespan, live = (p.split(",") for p in parts[2:6])
    for name, got, want in (("history", hist, 2), ("deadline", deadline, 2),
                            ("lifespan", lifespan, 2), ("liveliness", live, 3)):
        if len(got) != want:
            raise ValueError(f"QoS '{text}': {name} has {len(got)} ','-separated parts, expected {want}")

    def enum(table, s, default, what):
        if s == "":
            return default
        if s not in table:
            raise ValueError(f"QoS '{text}': {what} value '{s}' is not one rmw_zenoh accepts")
        return table[s]

    def num(s, default, what):
        if s == "":
            return default
        if not DEC_RE.match(s):
            raise ValueError(f"QoS '{text}': {what} '{s}' is not a decimal number")
        return int(s)

    d = QOS_DEFAULT
    return {
        "reliability": enum(QOS_RELIABILITY, parts[0], d["reliability"], "reliability"),
        "durability": enum(QOS_DURABILITY, parts[1], d["durability"], "durability"),
        "history": enum(QOS_HISTORY, hist[0], d["history"], "history"),
        "depth": num(hist[1], d["depth"], "depth"),
        "deadline": [num(deadline[0], INF_S, "deadline sec"), num(deadline[1], INF_NS, "deadline nsec")],
        "lifespan": [num(lifespan[0], INF_S, "lifespan sec"), num(lifespan[1], INF_NS, "lifespan nsec")],
        "liveliness": enum(QOS_LIVELINESS, live[0], d["liveliness"], "liveliness"),
        "lease": [num(live[1], INF_S, "lease sec"), num(live[2], INF_NS, "lease nsec")],
    }


def parse_token(keyexpr, domain):
    """Splits a liveliness token as Entity::make(keyexpr) does; ValueError with the reason."""
    parts = keyexpr.split("/")
    if len(parts) < 9:
        raise ValueError(f"{len(parts)} components, a token has at least 9")
    if any(p == "" for p in parts):
        raise ValueError("empty component")
    if parts[0] != ADMIN_SPACE:
        raise ValueError(f"admin space '{parts[0]}' is not {ADMIN_SPACE}")
    if parts[1] != str(domain):
        raise ValueError(f"domain '{parts[1]}' is not {domain}")
    kind = parts[5]
    if kind not in ENTITY_KINDS:
        raise ValueError(f"entity kind '{kind}' is not one of {'/'.join(ENTITY_KINDS)}")
    want = 9 if kind == "NN" else 13
    if len(parts) != want:
        raise ValueError(f"{len(parts)} components, a {kind} token has {want}")
    zid, nid, eid = parts[2], parts[3], parts[4]
    if not HEX_RE.match(zid):
        raise ValueError(f"zid '{zid}' is not a lowercase hex Zenoh id")
    if not DEC_RE.match(nid) or not DEC_RE.match(eid):
        raise ValueError(f"nid '{nid}' / id '{eid}' not decimal")
    tok = {"keyexpr": keyexpr, "kind": kind, "zid": zid, "nid": nid, "id": eid,
           "enclave": demangle(parts[6]), "namespace": demangle(parts[7]), "node": demangle(parts[8])}
    if not tok["namespace"].startswith("/"):
        raise ValueError(f"namespace '{tok['namespace']}' does not start with '/'")
    if kind != "NN":
        tok["topic"] = demangle(parts[9])
        tok["type"] = demangle(parts[10])
        tok["hash"] = demangle(parts[11])
        if not RIHS_RE.match(tok["hash"]):
            raise ValueError(f"type hash '{tok['hash']}' is not RIHS01_<64 lowercase hex>")
        tok["qos_text"] = parts[12]
        tok["qos"] = keyexpr_to_qos(parts[12])
    return tok


def gid_of(keyexpr):
    """Entity::Entity: XXH3-128 of the token string; low64 then high64, little-endian."""
    import xxhash
    return xxhash.xxh3_128_intdigest(keyexpr.encode("utf-8"), seed=0).to_bytes(16, "little")


# ---------------------------------------------------------------------------------------------
# The emulator
# ---------------------------------------------------------------------------------------------
class Phase:
    def __init__(self, name, start, length):
        self.name, self.start, self.length = name, start, length

    @property
    def end(self):
        return self.start + self.length

    def active(self, t):
        return t is not None and self.start <= t < self.end


class Robot:
    def __init__(self, args):
        self.args = args
        from rosbags.typesys import Stores, get_typestore
        self.ts = get_typestore(Stores.ROS2_JAZZY)
        self.T = self.ts.types
        self.lock = threading.RLock()
        self.stop = threading.Event()
        self.failures = []
        self.failure_repeats = []
        self.failure_kinds = {}
        self.failures_total = 0
        self.checks = {}
        self.ns = args.namespace
        self.domain = args.domain
        self.tol = args.tolerance
        self.control_period = 1.0 / args.control_hz
        self.watchdog_grace = 2 * self.control_period + 0.3
        # Robot state (unicycle).
        self.x = self.y = self.yaw = 0.0
        self.v = self.w = 0.0
        self.last_cmd_mono = None
        # Reception state.
        self.t0 = None
        self.samples_received = 0
        self.cmd_vel_samples = 0
        self.last_seq = {}
        self.gids_seen = {}
        self.gid_keys = {}
        self.remote_tokens = {}      # keyexpr -> parsed token (or None if it did not parse)
        self.deleted_tokens = []
        self.own_tokens = []
        self.transport_zids = set()
        self.transport_listener_ok = False
        # Phases.
        self.estop = Phase("estop", args.estop_at, args.estop_for) if args.estop_at is not None else None
        self.cam_stop = (Phase("camera_stop", args.camera_stop_at, args.camera_stop_for)
                         if args.camera_stop_at is not None else None)
        self.teleop = Phase("teleop", args.teleop_at, args.teleop_for) if args.teleop_at is not None else None
        # Topics.
        if args.camera == "compressed":
            self.camera_topic, self.camera_type = self.topic("camera/image/compressed"), "sensor_msgs/msg/CompressedImage"
        else:
            self.camera_topic, self.camera_type = self.topic("camera/image_raw"), "sensor_msgs/msg/Image"
        self.cmd_vel_topic = self.topic("cmd_vel")
        self.cmd_vel_key = topic_keyexpr(self.domain, self.cmd_vel_topic, "geometry_msgs/msg/Twist",
                                         self.hash("geometry_msgs/msg/Twist"))
        self.expected_subs = {
            self.camera_topic: self.camera_type,
            self.topic("odom"): "nav_msgs/msg/Odometry",
            self.topic("estop"): "std_msgs/msg/Bool",
            self.topic("teleop/cmd_vel"): "geometry_msgs/msg/Twist",
        }

    # -- helpers ------------------------------------------------------------------------------
    def topic(self, rel):
        return self.ns.rstrip("/") + "/" + rel

    def hash(self, ros_type):
        return self.ts.hash_rihs01(ros_type)

    def fail(self, text, kind=None):
        """Records a failure. Failures of one `kind` are listed once (the first occurrence's text)
        with a repeat count appended in the report; every occurrence counts in failures_total."""
        with self.lock:
            self.failures_total += 1
            if self.args.verbose:
                print(f"FAIL {text}", file=sys.stderr, flush=True)
            if kind is not None and kind in self.failure_kinds:
                self.failure_repeats[self.failure_kinds[kind]] += 1
                return
            if len(self.failures) < MAX_FAILURES:
                if kind is not None:
                    self.failure_kinds[kind] = len(self.failures)
                self.failures.append(text)
                self.failure_repeats.append(0)

    def count(self, name, n=1):
        with self.lock:
            self.checks[name] = self.checks.get(name, 0) + n

    def now_t(self):
        """Seconds since t0 (first cmd_vel sample), or None before it."""
        return None if self.t0 is None else time.monotonic() - self.t0

    def stamp(self):
        ns = time.time_ns()
        return self.T["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)

    def header(self, frame):
        return self.T["std_msgs/msg/Header"](stamp=self.stamp(), frame_id=frame)

    # -- session ------------------------------------------------------------------------------
    def open(self):
        import zenoh
        self.zenoh = zenoh
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps("router"))
        conf.insert_json5("listen/endpoints", json.dumps([self.args.listen]))
        conf.insert_json5("connect/endpoints", "[]")
        conf.insert_json5("scouting/multicast/enabled", "false")
        self.session = zenoh.open(conf)
        self.zid = str(self.session.zid())
        try:
            self.transport_listener = self.session.info.declare_transport_events_listener(
                self.on_transport, history=True)
            self.transport_listener_ok = True
        except Exception as e:  # noqa: BLE001 - optional diagnostics
            print(f"transport events listener unavailable: {e}", file=sys.stderr)

        # Our node: id 0; entities 1.. (rmw_zenoh takes node and entity ids from one counter).
        node = "robot_emulator"
        self.node_token_ke = "/".join([ADMIN_SPACE, str(self.domain), self.zid, "0", "0", "NN",
                                       mangle("/"), mangle(self.ns), mangle(node)])
        self.tokens = [self.session.liveliness().declare_token(self.node_token_ke)]
        self.own_tokens.append(self.node_token_ke)
        self.next_id = 1
        reliable = dict(QOS_DEFAULT, depth=10)                       # rclcpp's default profile
        sensor = dict(QOS_DEFAULT, reliability="best_effort", depth=5)  # sensor data profile
        self.pub_odom = self.declare_pub(node, self.topic("odom"), "nav_msgs/msg/Odometry", reliable)
        self.pub_camera = self.declare_pub(node, self.camera_topic, self.camera_type, sensor)
        self.pub_teleop = self.declare_pub(node, self.topic("teleop/cmd_vel"), "geometry_msgs/msg/Twist", reliable)
        self.pub_estop = self.declare_pub(node, self.topic("estop"), "std_msgs/msg/Bool", reliable)

        # cmd_vel: subscribe wide ("**" also matches zero chunks) so that a wrong domain, type
        # name or hash is received and reported rather than silently missed.
        sub_ke = self.entity_token(node, "MS", self.cmd_vel_topic, "geometry_msgs/msg/Twist", reliable)
        self.tokens.append(self.session.liveliness().declare_token(sub_ke))
        self.own_tokens.append(sub_ke)
        self.sub_cmd = self.session.declare_subscriber(
            "**/cmd_vel/**", self.on_cmd_vel, allowed_origin=zenoh.Locality.REMOTE)
        self.sub_lv = self.session.liveliness().declare_subscriber(
            f"{ADMIN_SPACE}/{self.domain}/**", self.on_liveliness, history=True)

    def entity_token(self, node, kind, topic, ros_type, qos):
        eid = self.next_id
        self.next_id += 1
        return "/".join([ADMIN_SPACE, str(self.domain), self.zid, "0", str(eid), kind, mangle("/"),
                         mangle(self.ns), mangle(node), mangle(topic), mangle(dds_type_name(ros_type)),
                         mangle(self.hash(ros_type)), qos_to_keyexpr(qos)])

    def declare_pub(self, node, topic, ros_type, qos):
        z = self.zenoh
        token_ke = self.entity_token(node, "MP", topic, ros_type, qos)
        key = topic_keyexpr(self.domain, topic, ros_type, self.hash(ros_type))
        reliability = z.Reliability.RELIABLE if qos["reliability"] == "reliable" else z.Reliability.BEST_EFFORT
        pub = self.session.declare_publisher(key, reliability=reliability,
                                             congestion_control=z.CongestionControl.DROP)
        self.tokens.append(self.session.liveliness().declare_token(token_ke))
        self.own_tokens.append(token_ke)
        return {"pub": pub, "type": ros_type, "gid": gid_of(token_ke), "seq": 1, "key": key}

    def publish(self, p, msg):
        from zenoh import ext
        payload = bytes(self.ts.serialize_cdr(msg, p["type"]))
        att = ext.z_serialize((ext.Int64(p["seq"]), ext.Int64(time.time_ns()), p["gid"]))
        p["seq"] += 1
        p["pub"].put(payload, attachment=att)

    # -- callbacks ----------------------------------------------------------------------------
    def on_transport(self, event):
        try:
            with self.lock:
                self.transport_zids.add(str(event.transport.zid))
        except Exception as e:  # noqa: BLE001
            self.fail(f"internal: transport event: {e!r}")

    def on_liveliness(self, sample):
        try:
            ke = str(sample.key_expr)
            if sample.kind == self.zenoh.SampleKind.DELETE:
                with self.lock:
                    self.deleted_tokens.append(ke)
                return
            if ke in self.own_tokens:
                return
            try:
                tok = parse_token(ke, self.domain)
                self.count("token_parsed")
            except ValueError as e:
                tok = None
                self.fail(f"liveliness token does not parse ({e}): {ke}")
            with self.lock:
                self.remote_tokens[ke] = tok
        except Exception as e:  # noqa: BLE001
            self.fail(f"internal: liveliness callback: {e!r}")

    def on_cmd_vel(self, sample):
        try:
            self.handle_cmd_vel(sample)
        except Exception as e:  # noqa: BLE001
            self.fail(f"internal: cmd_vel callback: {e!r}")

    def handle_cmd_vel(self, sample):
        from zenoh import ext
        mono = time.monotonic()
        wall_ns = time.time_ns()
        key = str(sample.key_expr)
        payload = sample.payload.to_bytes()
        attachment = sample.attachment.to_bytes() if sample.attachment is not None else None
        with self.lock:
            self.samples_received += 1
            n = self.samples_received
            if self.t0 is None:
                self.t0 = mono
            t = mono - self.t0
        where = f"cmd_vel sample #{n} (t={t:.3f}s)"
        key_ok = key == self.cmd_vel_key
        if key_ok:
            self.count("cmd_vel_keyexpr")
        else:
            self.fail(f"{where} on key expression '{key}', expected '{self.cmd_vel_key}'", ("key", key))

        twist = None
        try:
            if payload[:4] != b"\x00\x01\x00\x00":
                raise ValueError(f"encapsulation header {payload[:4].hex()} is not 00010000 (CDR_LE)")
            twist = self.ts.deserialize_cdr(payload, "geometry_msgs/msg/Twist")
            size = len(self.ts.serialize_cdr(twist, "geometry_msgs/msg/Twist"))
            if len(payload) != size:
                raise ValueError(f"{len(payload)} bytes, a Twist serialises to {size}")
            vals = [twist.linear.x, twist.linear.y, twist.linear.z,
                    twist.angular.x, twist.angular.y, twist.angular.z]
            if not all(math.isfinite(v) for v in vals):
                raise ValueError(f"non-finite value in {vals}")
            self.count("cmd_vel_cdr")
        except Exception as e:  # noqa: BLE001
            twist = None
            shown = payload[:128].hex() + ("..." if len(payload) > 128 else "")
            self.fail(f"{where}: payload {shown} ({len(payload)} bytes) is not a geometry_msgs/msg/Twist "
                      f"in CDR: {e}",
                      ("cdr", type(e).__name__, str(e)[:40]))

        if attachment is None:
            self.fail(f"{where}: no attachment", ("no attachment",))
        else:
            try:
                seq, stamp, gid = ext.z_deserialize(tuple[ext.Int64, ext.Int64, bytes],
                                                    self.zenoh.ZBytes(attachment))
                gid = bytes(gid)
                if len(gid) != 16:
                    raise ValueError(f"GID of {len(gid)} bytes, expected 16")
                again = ext.z_serialize((ext.Int64(seq), ext.Int64(stamp), gid)).to_bytes()
                if again != attachment:
                    raise ValueError(f"{len(attachment)} bytes, the canonical encoding has {len(again)}")
            except Exception as e:  # noqa: BLE001
                self.fail(f"{where}: attachment {attachment[:64].hex()} ({len(attachment)} bytes) does not decode as "
                          f"(int64 sequence_number, int64 source_timestamp, [u8;16] gid): {e}",
                          ("attachment", len(attachment)))
            else:
                self.count("attachment")
                with self.lock:
                    last = self.last_seq.get(gid)
                    self.last_seq[gid] = seq
                    self.gids_seen[gid] = self.gids_seen.get(gid, 0) + 1
                    self.gid_keys.setdefault(gid, set()).add(key)
                if last is None:
                    if seq < 1:
                        self.fail(f"{where}: first sequence number {seq} from GID {gid.hex()}; "
                                  "rmw_zenoh numbers publications from 1")
                    else:
                        self.count("sequence_number")
                elif seq != last + 1:
                    self.fail(f"{where}: sequence number {seq} after {last} from GID {gid.hex()} "
                              "(expected +1)", ("seq", gid))
                else:
                    self.count("sequence_number")
                skew = (stamp - wall_ns) / 1e9
                if abs(skew) <= 5.0:
                    self.count("source_timestamp")
                else:
                    self.fail(f"{where}: source_timestamp {stamp} is {skew:+.3f}s from the emulator's clock",
                              ("timestamp",))

        if not key_ok or twist is None:
            return
        with self.lock:
            self.cmd_vel_samples += 1
            self.v, self.w = float(twist.linear.x), float(twist.angular.z)
            self.last_cmd_mono = mono
        self.check_phases(t, vals, where)

    def check_phases(self, t, vals, where):
        tol = self.tol
        zero = all(abs(v) <= tol for v in vals)
        if self.estop is not None and self.estop.start + 0.6 <= t < self.estop.end:
            self.count("estop_window_samples")
            if zero:
                self.count("estop_zero")
            else:
                self.fail(f"{where}: cmd_vel {vals} during the e-stop "
                          f"[{self.estop.start}, {self.estop.end}) s, expected zero", ("estop",))
        if self.cam_stop is not None and self.cam_stop.start + self.watchdog_grace <= t < self.cam_stop.end:
            self.count("camera_stop_window_samples")
            if zero:
                self.count("camera_stop_zero")
            else:
                self.fail(f"{where}: cmd_vel {vals} {t - self.cam_stop.start:.3f}s into the camera stop "
                          f"[{self.cam_stop.start}, {self.cam_stop.end}) s, expected zero (watchdog)",
                          ("camera_stop",))
        if self.teleop is not None and self.teleop.start + 0.6 <= t < self.teleop.end:
            self.count("teleop_window_samples")
            want = [self.args.teleop_v, 0.0, 0.0, 0.0, 0.0, self.args.teleop_w]
            if all(abs(a - b) <= tol for a, b in zip(vals, want)):
                self.count("teleop_match")
            elif zero and self.overlap_stop(t):
                self.count("teleop_zero_overlap")
            else:
                self.fail(f"{where}: cmd_vel {vals} during teleop [{self.teleop.start}, {self.teleop.end}) s, "
                          f"expected {want} (or zero during an overlapping e-stop/camera stop)", ("teleop",))

    def overlap_stop(self, t):
        """Inside an e-stop or camera stop, or within the watchdog grace after its end."""
        for ph in (self.estop, self.cam_stop):
            if ph is not None and ph.start <= t < ph.end + self.watchdog_grace:
                return True
        return False

    # -- publications -------------------------------------------------------------------------
    def image(self):
        import numpy as np
        w, h = self.args.width, self.args.height
        with self.lock:
            x, y, yaw = self.x, self.y, self.yaw
        u = np.arange(w, dtype=np.float64)[None, :]
        v = np.arange(h, dtype=np.float64)[:, None]
        phase = 2 * math.pi * 3 * u / w + 4.0 * yaw + 2.0 * x
        shade = 0.55 + 0.45 * v / max(h - 1, 1)
        r = 127.5 + 127.5 * np.sin(phase)
        g = 127.5 + 127.5 * np.sin(phase + 2 * math.pi / 3 + 1.5 * y)
        b = 127.5 + 127.5 * np.sin(phase + 4 * math.pi / 3)
        rgb = np.stack([r * shade, g * shade, b * shade], axis=-1)
        return np.clip(np.rint(rgb), 0, 255).astype(np.uint8)

    def publish_camera(self):
        import numpy as np
        rgb = self.image()
        hdr = self.header("camera")
        if self.args.camera == "compressed":
            from PIL import Image
            buf = io.BytesIO()
            Image.fromarray(rgb).save(buf, format="JPEG", quality=self.args.jpeg_quality)
            msg = self.T["sensor_msgs/msg/CompressedImage"](
                header=hdr, format="jpeg", data=np.frombuffer(buf.getvalue(), dtype=np.uint8))
        else:
            if self.args.camera == "rgb8":
                img = rgb
            elif self.args.camera == "bgr8":
                img = rgb[:, :, ::-1]
            else:
                img = np.rint(rgb.astype(np.float64) @ np.array([0.299, 0.587, 0.114])).astype(np.uint8)
            img = np.ascontiguousarray(img)
            channels = 1 if img.ndim == 2 else 3
            msg = self.T["sensor_msgs/msg/Image"](
                header=hdr, height=self.args.height, width=self.args.width, encoding=self.args.camera,
                is_bigendian=0, step=self.args.width * channels, data=img.reshape(-1))
        self.publish(self.pub_camera, msg)

    def publish_odom(self):
        import numpy as np
        T = self.T
        with self.lock:
            x, y, yaw, v, w = self.x, self.y, self.yaw, self.v, self.w
        pose = T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)))
        twist = T["geometry_msgs/msg/Twist"](
            linear=T["geometry_msgs/msg/Vector3"](x=v, y=0.0, z=0.0),
            angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=w))
        msg = T["nav_msgs/msg/Odometry"](
            header=self.header("odom"), child_frame_id="base_link",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36)))
        self.publish(self.pub_odom, msg)

    def publish_teleop(self):
        T = self.T
        self.publish(self.pub_teleop, T["geometry_msgs/msg/Twist"](
            linear=T["geometry_msgs/msg/Vector3"](x=self.args.teleop_v, y=0.0, z=0.0),
            angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=self.args.teleop_w)))

    def publish_estop(self, value):
        self.publish(self.pub_estop, self.T["std_msgs/msg/Bool"](data=value))

    def step_robot(self, dt):
        with self.lock:
            if self.args.cmd_timeout > 0 and (self.last_cmd_mono is None
                                              or time.monotonic() - self.last_cmd_mono > self.args.cmd_timeout):
                self.v = self.w = 0.0
            self.x += self.v * math.cos(self.yaw) * dt
            self.y += self.v * math.sin(self.yaw) * dt
            self.yaw = math.atan2(math.sin(self.yaw + self.w * dt), math.cos(self.yaw + self.w * dt))

    # -- main loop ----------------------------------------------------------------------------
    def run(self):
        odom_dt, cam_dt, teleop_dt, estop_dt = 0.05, 1.0 / self.args.camera_hz, 0.1, 0.2
        start = time.monotonic()
        deadline = start + self.args.duration if self.args.duration else None
        nxt = {"odom": start, "camera": start, "teleop": start, "estop": start}
        estop_false_left = 5
        while not self.stop.is_set():
            now = time.monotonic()
            if deadline is not None and now >= deadline:
                break
            t = self.now_t()
            try:
                if now >= nxt["odom"]:
                    self.step_robot(odom_dt)
                    self.publish_odom()
                    nxt["odom"] = max(nxt["odom"] + odom_dt, now - 0.5)
                if now >= nxt["camera"]:
                    if not (self.cam_stop is not None and self.cam_stop.active(t)):
                        self.publish_camera()
                    nxt["camera"] = max(nxt["camera"] + cam_dt, now - 0.5)
                if now >= nxt["teleop"]:
                    if self.teleop is not None and self.teleop.active(t):
                        self.publish_teleop()
                    nxt["teleop"] = max(nxt["teleop"] + teleop_dt, now - 0.5)
                if now >= nxt["estop"]:
                    if self.estop is not None and self.estop.active(t):
                        self.publish_estop(True)
                    elif self.estop is not None and t is not None and t >= self.estop.end and estop_false_left > 0:
                        self.publish_estop(False)
                        estop_false_left -= 1
                    nxt["estop"] = max(nxt["estop"] + estop_dt, now - 0.5)
            except Exception as e:  # noqa: BLE001
                self.fail(f"internal: publishing: {e!r}")
            wake = min(nxt.values())
            if deadline is not None:
                wake = min(wake, deadline)
            self.stop.wait(max(0.0, wake - time.monotonic()))

    # -- report -------------------------------------------------------------------------------
    def final_checks(self):
        with self.lock:
            tokens = dict(self.remote_tokens)
            gids = dict(self.gids_seen)
        parsed = [t for t in tokens.values() if t is not None]

        # The agent's node.
        nodes = [t for t in parsed if t["kind"] == "NN" and t["node"] == self.args.agent_node
                 and t["namespace"] == self.ns]
        self.checks["node_token"] = len(nodes)
        if not nodes:
            others = [t["keyexpr"] for t in parsed if t["kind"] == "NN"]
            self.fail(f"no NN liveliness token for node '{self.args.agent_node}' in namespace '{self.ns}' "
                      f"(node tokens seen: {others})")
        for n in nodes:
            if n["nid"] != n["id"]:
                self.fail(f"node token nid {n['nid']} != id {n['id']} (rmw_zenoh uses the node id for both): "
                          f"{n['keyexpr']}")
            if self.transport_listener_ok and n["zid"] not in self.transport_zids:
                self.fail(f"node token zid {n['zid']} is not the Zenoh id of any session connected to the "
                          f"emulator ({sorted(self.transport_zids)}): {n['keyexpr']}")
        node_ids = {(n["zid"], n["nid"]) for n in nodes}

        # Entities claiming to belong to the agent's node must use its zid and nid.
        agent_entities = [t for t in parsed if t["kind"] != "NN" and t["node"] == self.args.agent_node
                          and t["namespace"] == self.ns]
        for e in agent_entities:
            if nodes and (e["zid"], e["nid"]) not in node_ids:
                self.fail(f"{e['kind']} token's zid/nid {e['zid']}/{e['nid']} do not match the node token's "
                          f"{sorted(node_ids)}: {e['keyexpr']}")
            if nodes and e["enclave"] not in {n["enclave"] for n in nodes}:
                self.fail(f"{e['kind']} token's enclave '{e['enclave']}' differs from its node's: {e['keyexpr']}")

        def endpoint(kind, topic, ros_type, label):
            want_type, want_hash = dds_type_name(ros_type), self.hash(ros_type)
            on_topic = [e for e in agent_entities if e["kind"] == kind and e["topic"] == topic]
            good = [e for e in on_topic if e["type"] == want_type and e["hash"] == want_hash]
            self.checks[label] = len(good)
            for e in on_topic:
                if e not in good:
                    self.fail(f"{kind} token for {topic} has type '{e['type']}' hash '{e['hash']}', expected "
                              f"'{want_type}' '{want_hash}': {e['keyexpr']}")
            if not on_topic:
                seen = [e["keyexpr"] for e in parsed if e["kind"] == kind]
                self.fail(f"no {kind} liveliness token for {topic} ({ros_type}) from node "
                          f"'{self.args.agent_node}' in '{self.ns}' ({kind} tokens seen from any node: {seen})")
            return good

        endpoint("MP", self.cmd_vel_topic, "geometry_msgs/msg/Twist", f"MP {self.cmd_vel_topic}")
        for topic, ros_type in self.expected_subs.items():
            endpoint("MS", topic, ros_type, f"MS {topic}")

        # Every cmd_vel GID must be the XXH3-128 of exactly one MP token for the topic.
        mp_cmd = [t["keyexpr"] for t in parsed if t["kind"] == "MP" and t["topic"] == self.cmd_vel_topic]
        for gid, n in gids.items():
            matches = [ke for ke in mp_cmd if gid_of(ke) == gid]
            if len(matches) == 1:
                self.count("gid_matches_token", n)
                tok = tokens[matches[0]]
                announced = f"{self.domain}/{strip_slashes(tok['topic'])}/{tok['type']}/{tok['hash']}"
                stray = sorted(k for k in self.gid_keys.get(gid, ()) if k != announced)
                if stray:
                    self.fail(f"samples with GID {gid.hex()} arrived on {stray}, but its MP token announces "
                              f"'{announced}': {matches[0]}")
                continue
            elsewhere = [ke for ke in tokens if gid_of(ke) == gid]
            self.fail(f"GID {gid.hex()} of {n} cmd_vel sample(s) is the XXH3-128 of {len(matches)} MP tokens "
                      f"for {self.cmd_vel_topic} (expected exactly 1; MP tokens seen: {mp_cmd}; "
                      f"other tokens with this GID: {[k for k in elsewhere if k not in matches]}; "
                      f"expected GIDs: {[gid_of(k).hex() for k in mp_cmd]})")

        if self.cmd_vel_samples < 1:
            self.fail(f"no valid cmd_vel sample on '{self.cmd_vel_key}' "
                      f"({self.samples_received} sample(s) received on any cmd_vel key)")

        ended = self.now_t()
        if self.estop is not None and self.checks.get("estop_zero", 0) < 1:
            self.fail(f"e-stop check saw no zero cmd_vel in [{self.estop.start + 0.6}, {self.estop.end}) s "
                      f"after t0 (run ended at t={ended})")
        if self.cam_stop is not None and self.checks.get("camera_stop_zero", 0) < 1:
            self.fail(f"camera-stop check saw no zero cmd_vel in "
                      f"[{self.cam_stop.start + self.watchdog_grace:.3f}, {self.cam_stop.end}) s after t0 "
                      f"(run ended at t={ended})")
        if self.teleop is not None:
            if self.checks.get("teleop_window_samples", 0) < 1:
                self.fail(f"teleop check saw no cmd_vel in [{self.teleop.start + 0.6}, {self.teleop.end}) s "
                          f"after t0 (run ended at t={ended})")
            else:
                covered = all(self.overlap_stop(self.teleop.start + 0.6 + k * 0.01)
                              for k in range(int((self.teleop.length - 0.6) / 0.01) + 1))
                if not covered and self.checks.get("teleop_match", 0) < 1:
                    self.fail("teleop check: no cmd_vel equal to the teleop command "
                              f"({self.args.teleop_v}, {self.args.teleop_w})")

    def report(self):
        try:
            self.final_checks()
        except Exception as e:  # noqa: BLE001
            self.fail(f"internal: final checks: {e!r}")
        with self.lock:
            agent_qos = {t["keyexpr"]: t["qos"] for t in self.remote_tokens.values()
                         if t is not None and "qos" in t}
            rep = {
                "ok": self.failures_total == 0,
                "failures": [f if n == 0 else f"{f} [and {n} more like it]"
                             for f, n in zip(self.failures, self.failure_repeats)],
                "failures_total": self.failures_total,
                "cmd_vel_samples": self.cmd_vel_samples,
                "cmd_vel_samples_received": self.samples_received,
                "tokens": sorted(self.remote_tokens),
                "tokens_deleted": list(self.deleted_tokens),
                "token_qos": agent_qos,
                "own_tokens": list(self.own_tokens),
                "zid": self.zid,
                "transport_zids": sorted(self.transport_zids),
                "expected_cmd_vel_keyexpr": self.cmd_vel_key,
                "checks": dict(sorted(self.checks.items())),
                "phases": {ph.name: [ph.start, ph.end] for ph in (self.estop, self.cam_stop, self.teleop)
                           if ph is not None},
                "t_end": self.now_t(),
                "robot": {"x": self.x, "y": self.y, "yaw": self.yaw},
            }
        return rep

    def close(self):
        for attr in ("sub_cmd", "sub_lv"):
            try:
                getattr(self, attr).undeclare()
            except Exception:  # noqa: BLE001
                pass
        try:
            self.session.close()
        except Exception:  # noqa: BLE001
            pass


def write_report(path, rep):
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(rep, f, indent=1)
        f.write("\n")
    os.replace(tmp, path)


def parse_args(argv):
    p = argparse.ArgumentParser(
        description="Emulated ROS 2 robot over rmw_zenoh's wire format (Zenoh router + base/camera/"
                    "teleop/e-stop nodes) that checks what a robot agent sends. Phase times are seconds "
                    "after t0, the first cmd_vel sample received.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--listen", default="tcp/127.0.0.1:7447", help="Zenoh endpoint the router listens on")
    p.add_argument("--domain", type=int, default=0, help="ROS domain id (first key expression chunk)")
    p.add_argument("--namespace", default="/robot1", help="namespace of the robot's topics and of both nodes")
    p.add_argument("--agent-node", default="navifleet_agent", help="node name the agent must declare")
    p.add_argument("--camera", choices=["compressed", "rgb8", "bgr8", "mono8"], default="compressed",
                   help="compressed: sensor_msgs/CompressedImage (jpeg) on <ns>/camera/image/compressed; "
                        "else sensor_msgs/Image with that encoding on <ns>/camera/image_raw")
    p.add_argument("--camera-hz", type=float, default=10.0, help="camera rate")
    p.add_argument("--width", type=int, default=160, help="image width")
    p.add_argument("--height", type=int, default=120, help="image height")
    p.add_argument("--jpeg-quality", type=int, default=85, help="Pillow JPEG quality")
    p.add_argument("--control-hz", type=float, default=4.0,
                   help="the agent's control rate; the camera-stop check starts 2 periods + 0.3 s in")
    p.add_argument("--tolerance", type=float, default=1e-6,
                   help="max abs difference for 'zero' and for 'equals the teleop command'")
    p.add_argument("--cmd-timeout", type=float, default=1.0,
                   help="the emulated base stops when cmd_vel is older than this (0: never)")
    p.add_argument("--teleop-at", type=float, default=None,
                   help="start of the teleop phase: Twist on <ns>/teleop/cmd_vel at 10 Hz")
    p.add_argument("--teleop-for", type=float, default=3.0, help="teleop phase length")
    p.add_argument("--teleop-v", type=float, default=0.3, help="teleop linear.x")
    p.add_argument("--teleop-w", type=float, default=0.0, help="teleop angular.z")
    p.add_argument("--estop-at", type=float, default=None,
                   help="start of the e-stop phase: Bool true on <ns>/estop at 5 Hz, then false 5 times")
    p.add_argument("--estop-for", type=float, default=2.0, help="e-stop phase length")
    p.add_argument("--camera-stop-at", type=float, default=None, help="start of a camera outage")
    p.add_argument("--camera-stop-for", type=float, default=2.0, help="camera outage length")
    p.add_argument("--duration", type=float, default=None,
                   help="end (and write the report) this many seconds after 'ready'; default: until SIGTERM/SIGINT")
    p.add_argument("--report", default=None, help="write the JSON report here (also printed to stderr)")
    p.add_argument("--verbose", action="store_true", help="print each failure to stderr as it happens")
    a = p.parse_args(argv)
    if not a.namespace.startswith("/") or (a.namespace != "/" and a.namespace.endswith("/")):
        p.error("--namespace must start with '/' and not end with '/' (or be '/')")
    if a.teleop_at is not None and a.teleop_for <= 0.6:
        p.error("--teleop-for must exceed the 0.6 s settling time")
    return a


def main(argv):
    args = parse_args(argv)
    robot = Robot(args)

    def on_signal(signum, _frame):
        robot.stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        robot.open()
    except Exception as e:  # noqa: BLE001
        rep = {"ok": False, "failures": [f"could not start: {e!r}"], "cmd_vel_samples": 0, "tokens": [],
               "checks": {}, "robot": {"x": 0.0, "y": 0.0, "yaw": 0.0}}
        if args.report:
            write_report(args.report, rep)
        print(f"could not start: {e!r}", file=sys.stderr)
        return 2
    print(f"ready {robot.zid}", flush=True)
    robot.run()
    rep = robot.report()
    if args.report:
        write_report(args.report, rep)
    robot.close()
    print(json.dumps({k: rep[k] for k in ("ok", "failures_total", "cmd_vel_samples", "checks")}),
          file=sys.stderr, flush=True)
    for f in rep["failures"][:20]:
        print(f"FAIL {f}", file=sys.stderr)
    return 0 if rep["ok"] else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
