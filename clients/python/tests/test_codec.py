"""The Python codec against the Rust one: ``golden/envelopes.json`` holds the envelopes the Rust
encoder writes for the messages ``protocol/tests/env_golden.rs`` builds; the same messages are
built here, by hand, and must encode to exactly those bytes and decode from them. Then the
reader's refusals: every malformed input is a ``DecodeError``, never another exception.

Run: ``python3 -m unittest discover -s clients/python/tests`` (the Rust test
``clients_python`` in navifleet-protocol runs it under ``cargo test``)."""

import json
import math
import os
import struct
import sys
import unittest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from navifleet_env import codec, messages as m  # noqa: E402
from navifleet_env.codec import DecodeError, UnsupportedVersion  # noqa: E402

GOLDEN = os.path.join(os.path.dirname(__file__), "golden", "envelopes.json")
NONCE = 0x0123_4567_89AB_CDEF


def rgb(w, h, seed):
    return m.EnvImage(m.RGB8, w, h, bytes(((i * 31) + seed) & 0xFF for i in range(w * h * 3)))


def jpeg_like(w, h):
    return m.EnvImage(m.JPEG, w, h, bytes([0xFF, 0xD8, 0xFF, 0xE0, 0x00, 0x10]))


def observation(image):
    return m.EnvObservation(image, m.EnvPose(1.5, -0.25, math.pi / 2), 0.75)


def golden_messages():
    """The messages of protocol/tests/env_golden.rs, by name."""
    return {
        "reset": m.EnvReset(NONCE, m.EnvTask("corridor", 70_000, "basic", 3)),
        "started": m.EnvStarted(
            episode=NONCE, map_id="corridor-w70000-basic-t3", world_id="corridor-w70000", action=m.VELOCITY,
            control_rate_hz=4.0, max_v=0.3, max_w=0.4,
            map=[m.EnvMapNode(rgb(2, 2, 1), (0.0, 0.0)), m.EnvMapNode(rgb(2, 2, 2), None),
                 m.EnvMapNode(rgb(2, 2, 3), (2.5, -1.0))],
            goal_node=2, goal_position=(2.5, -1.0), observation=observation(jpeg_like(2, 2)),
            info=[m.EnvInfoEntry("simulator", "corridor 0.1 é")]),
        "act-velocity": m.EnvAct(NONCE, 1, m.EnvAction(m.VELOCITY, 0.25, -0.125)),
        "act-waypoint": m.EnvAct(42, 300, m.EnvAction(m.WAYPOINT, 0.5, 0.1)),
        "step": m.EnvStep(42, 300, observation(rgb(3, 1, 9)), True, False, None, []),
        "step-done": m.EnvStep(42, 65_536, observation(rgb(1, 1, 0)), False, True,
                               m.TERMINATIONS.index("goal_reached"),
                               [m.EnvInfoEntry("distance_m", "0.42"), m.EnvInfoEntry("reward", "1")]),
        "refusal": m.EnvRefusal(42, m.NOT_RUNNING, "episode 42 is not running"),
    }


class GoldenBytes(unittest.TestCase):
    def setUp(self):
        with open(GOLDEN, encoding="utf-8") as f:
            self.golden = json.load(f)

    def test_the_same_names(self):
        self.assertEqual(sorted(self.golden), sorted(golden_messages()))

    def test_encode_writes_the_rust_bytes(self):
        for name, msg in golden_messages().items():
            with self.subTest(name):
                self.assertEqual(m.encode(msg).hex(), self.golden[name])

    def test_decode_reads_the_rust_bytes(self):
        for name, msg in golden_messages().items():
            with self.subTest(name):
                self.assertEqual(m.decode(bytes.fromhex(self.golden[name]), type(msg)), msg)

    def test_the_header_is_magic_version_kind_length(self):
        data = bytes.fromhex(self.golden["act-waypoint"])
        self.assertEqual(data[:2], b"NF")
        self.assertEqual(struct.unpack("<HHI", data[2:10]), (1, 0x0603, len(data) - 10))


class Varints(unittest.TestCase):
    def test_tiers_and_markers(self):
        for value, want in [(0, "00"), (250, "fa"), (251, "fbfb00"), (65_535, "fbffff"), (65_536, "fc00000100"),
                            (2**32 - 1, "fcffffffff"), (2**32, "fd0000000001000000"), (2**64 - 1, "fd" + "ff" * 8)]:
            w = codec.Writer()
            w.u64(value)
            self.assertEqual(w.buf.hex(), want, value)
            self.assertEqual(codec.Reader(bytes.fromhex(want)).u64(), value)

    def test_wider_forms_are_read_and_too_wide_are_refused(self):
        self.assertEqual(codec.Reader(bytes.fromhex("fb0500")).u32(), 5)
        with self.assertRaises(DecodeError):
            codec.Reader(bytes.fromhex("fd0100000000000000")).u32()
        for bad in ["fe", "ff", "fb00"]:
            with self.assertRaises(DecodeError):
                codec.Reader(bytes.fromhex(bad)).u64()

    def test_out_of_range_values_are_not_written(self):
        for bad in [-1, 2**64, 1.5, True]:
            with self.assertRaises(ValueError):
                codec.Writer().u64(bad)
        with self.assertRaises(ValueError):
            codec.Writer().u32(2**32)


class Refusals(unittest.TestCase):
    def good(self):
        return m.encode(golden_messages()["step"])

    def test_another_version_names_the_side_to_upgrade(self):
        data = bytearray(self.good())
        data[2] = 2
        with self.assertRaises(UnsupportedVersion) as e:
            m.decode(bytes(data))
        self.assertIn("protocol v2", str(e.exception))
        self.assertIn("upgrade this node", str(e.exception))
        data[2] = 0
        with self.assertRaises(UnsupportedVersion) as e:
            m.decode(bytes(data))
        self.assertIn("upgrade the peer", str(e.exception))

    def test_header_errors(self):
        good = self.good()
        cases = {
            "magic": b"XY" + good[2:],
            "truncated header": good[:6],
            "unknown kind": good[:4] + struct.pack("<H", 0x0699) + good[6:],
            "over the limit": good[:6] + struct.pack("<I", codec.DOCUMENT_LIMIT + 1) + good[10:],
            "truncated body": good[:-1],
            "trailing": good + b"\x00",
            "kind mismatch": m.encode(golden_messages()["refusal"]),
        }
        for name, data in cases.items():
            with self.subTest(name), self.assertRaises(DecodeError):
                m.decode(data, m.EnvStep)

    def test_body_errors(self):
        step = golden_messages()["step"]
        body = bytearray(m.encode(step)[10:])
        # collided is the byte after the observation: 2 is not a bool.
        at = len(body) - 4  # collided, success, done tag, info count
        body[at] = 2
        with self.assertRaises(DecodeError):
            m.decode(codec.envelope(0x0604, bytes(body), codec.DOCUMENT_LIMIT))
        body[at] = 1
        body[at + 2] = 7  # Option tag
        with self.assertRaises(DecodeError):
            m.decode(codec.envelope(0x0604, bytes(body), codec.DOCUMENT_LIMIT))
        # A string that is not UTF-8, a sequence longer than the bytes left, an enum past its variants.
        bad_utf8 = codec.envelope(0x0605, b"\x00\x00\x02\xff\xfe", codec.CONTROL_LIMIT)
        long_seq = codec.envelope(0x0604, bytes(body[:at + 3]) + b"\xfc\xff\xff\xff\x7f", codec.DOCUMENT_LIMIT)
        bad_variant = codec.envelope(0x0605, b"\x00\x09\x00", codec.CONTROL_LIMIT)
        for data in (bad_utf8, long_seq, bad_variant):
            with self.assertRaises(DecodeError):
                m.decode(data)

    def test_validation_runs_on_both_ends(self):
        started = golden_messages()["started"]
        started.goal_node = 3
        with self.assertRaises(m.InvalidMessage) as e:
            m.encode(started)
        self.assertEqual(e.exception.field, "goal_node")
        step = golden_messages()["step"]
        step.observation.image.data = step.observation.image.data[:-1]
        body = m._body(step)
        with self.assertRaises(m.InvalidMessage):
            m.decode(codec.envelope(0x0604, body, codec.DOCUMENT_LIMIT))
        with self.assertRaises(m.InvalidMessage):
            m.encode(m.EnvAct(1, 0, m.EnvAction(m.VELOCITY, 0.0, 0.0)))
        with self.assertRaises(m.InvalidMessage):
            m.encode(m.EnvAct(1, 1, m.EnvAction(m.VELOCITY, math.nan, 0.0)))

    def test_random_damage_is_always_a_decode_error(self):
        import random

        rng = random.Random(7)
        with open(GOLDEN, encoding="utf-8") as f:
            seeds = [bytes.fromhex(v) for v in json.load(f).values()]
        for _ in range(3000):
            data = bytearray(rng.choice(seeds))
            for _ in range(rng.randint(1, 4)):
                op = rng.randrange(3)
                if op == 0 and data:
                    data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
                elif op == 1:
                    del data[rng.randrange(len(data) + 1):]
                else:
                    data[rng.randrange(len(data) + 1):0] = bytes(rng.randrange(256) for _ in range(3))
            try:
                msg = m.decode(bytes(data))
            except DecodeError:
                continue
            self.assertEqual(m.decode(m.encode(msg)), msg)


if __name__ == "__main__":
    unittest.main()
