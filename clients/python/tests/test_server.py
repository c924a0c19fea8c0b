"""EnvService without a network: a small Gymnasium environment (a robot on a line, a 4×3 image
that changes with its position) wrapped as a topological-map task, driven by encoded requests
exactly as a navifleet client sends them."""

import json
import os
import sys
import tempfile
import unittest

import gymnasium
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from navifleet_env import EnvService, TaskError, TopoMap, TopoMapWrapper  # noqa: E402
from navifleet_env import messages as m  # noqa: E402


class LineEnv(gymnasium.Env):
    """x moves by v / 4 per step; the image's red channel is 40·x; ends after 6 steps."""

    def __init__(self):
        self.observation_space = gymnasium.spaces.Dict(
            {"image": gymnasium.spaces.Box(0, 255, (3, 4, 3), np.uint8)})
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.x, self.steps, self.actions = 0.0, 0, []

    def frame(self, x):
        img = np.zeros((3, 4, 3), np.uint8)
        img[:, :, 0] = int(min(255, 40 * x))
        return img

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if options and options.get("task") == "flying":
            raise TaskError("this robot cannot fly")
        if options and options.get("task") == "broken":
            raise RuntimeError("simulator crashed")
        self.x, self.steps = float(seed or 0) * 0.1, 0
        return {"image": self.frame(self.x)}, {"pose": (self.x, 0.0, 0.0), "world": options.get("scene", "")}

    def step(self, action):
        self.actions.append(np.asarray(action).tolist())
        self.x += float(action[0]) / 4
        self.steps += 1
        info = {"pose": (self.x, 0.0, 0.0), "collided": self.x < 0}
        return {"image": self.frame(self.x)}, 1.0, False, self.steps >= 6, info


def line_map(env, obs, info, options):
    xs = [0.0, 0.5, 1.0]
    return TopoMap(images=[env.frame(x) for x in xs], positions=[(x, 0.0) for x in xs],
                   map_id=f"line-{options['task']}", world_id=options["scene"])


def reset(episode, task="basic", seed=0):
    return m.encode(m.EnvReset(episode, m.EnvTask("hall", 1, task, seed)))


def act(episode, step, v=1.0, kind=m.VELOCITY):
    return m.encode(m.EnvAct(episode, step, m.EnvAction(kind, v, 0.0)))


class Service(unittest.TestCase):
    def setUp(self):
        self.inner = LineEnv()
        self.log = tempfile.NamedTemporaryFile(suffix=".jsonl", delete=False).name
        env = TopoMapWrapper(self.inner, line_map, goal_radius_m=0.1)
        self.svc = EnvService(env, image_encoding="rgb8", episode_log=self.log)

    def tearDown(self):
        os.unlink(self.log)

    def test_an_episode_reaches_the_goal_and_retries_are_answered_again(self):
        started = m.decode(self.svc.handle_reset(reset(7)), m.EnvStarted)
        self.assertEqual((started.episode, started.map_id, started.world_id), (7, "line-basic", "hall"))
        self.assertEqual((len(started.map), started.goal_node, started.goal_position), (3, 2, (1.0, 0.0)))
        self.assertEqual(started.map[1].image.data[0], 20)
        self.assertEqual(started.info, [m.EnvInfoEntry("world", "hall")])
        # A repeated reset of the same episode does not reset again.
        self.assertEqual(self.svc.handle_reset(reset(7)), self.svc.handle_reset(reset(7)))
        first = self.svc.handle_act(act(7, 1, 2.0))
        self.assertEqual(self.svc.handle_act(act(7, 1, 2.0)), first, "a retried step is not stepped twice")
        self.assertEqual(len(self.inner.actions), 1)
        s1 = m.decode(first, m.EnvStep)
        self.assertEqual((s1.step, s1.done, s1.observation.pose.x, s1.observation.time_s), (1, None, 0.5, 0.25))
        s2 = m.decode(self.svc.handle_act(act(7, 2, 2.0)), m.EnvStep)
        self.assertEqual((s2.success, m.TERMINATIONS[s2.done]), (True, "goal_reached"))
        self.assertIn(m.EnvInfoEntry("goal_distance_m", "0.0"), s2.info)
        after = m.decode(self.svc.handle_act(act(7, 3)), m.EnvRefusal)
        self.assertEqual(m.ERROR_KINDS[after.kind], "NotRunning")
        with open(self.log, encoding="utf-8") as f:
            (record,) = [json.loads(line) for line in f]
        self.assertEqual((record["steps"], record["done"], record["success"]), (2, "goal_reached", True))
        self.assertEqual(record["actions"], [["velocity", 2.0, 0.0], ["velocity", 2.0, 0.0]])
        self.assertEqual(record["task"], {"scene": "hall", "world_seed": 1, "task": "basic", "seed": 0})

    def test_time_limit_is_a_timeout(self):
        self.svc.handle_reset(reset(8))
        steps = [m.decode(self.svc.handle_act(act(8, i, 0.0)), m.EnvStep) for i in range(1, 7)]
        self.assertEqual([s.done for s in steps[:5]], [None] * 5)
        self.assertEqual(m.TERMINATIONS[steps[5].done], "timeout")

    def test_refusals(self):
        def refusal(data):
            r = m.decode(data, m.EnvRefusal)
            return m.ERROR_KINDS[r.kind], r.message
        self.assertEqual(refusal(self.svc.handle_reset(b"junk"))[0], "BadRequest")
        kind, message = refusal(self.svc.handle_reset(reset(1, "flying")))
        self.assertEqual((kind, message), ("BadTask", "this robot cannot fly"))
        kind, message = refusal(self.svc.handle_reset(reset(2, "broken")))
        self.assertEqual(kind, "Failed")
        self.assertIn("simulator crashed", message)
        self.assertEqual(refusal(self.svc.handle_act(act(3, 1)))[0], "NotRunning")
        self.svc.handle_reset(reset(3))
        self.assertIn("out of order", refusal(self.svc.handle_act(act(3, 2)))[1])
        self.assertIn("takes velocity actions", refusal(self.svc.handle_act(act(3, 1, kind=m.WAYPOINT)))[1])
        newer = bytearray(act(3, 1))
        newer[2] = 2
        kind, message = refusal(self.svc.handle_act(bytes(newer)))
        self.assertEqual(kind, "BadRequest")
        self.assertIn("protocol v2", message)

    def test_an_env_without_a_map_is_refused(self):
        svc = EnvService(LineEnv())
        kind = m.decode(svc.handle_reset(reset(1)), m.EnvRefusal)
        self.assertEqual(m.ERROR_KINDS[kind.kind], "BadTask")
        self.assertIn("TopoMapWrapper", kind.message)

    def test_jpeg_frames_decode_to_the_image(self):
        from io import BytesIO

        from PIL import Image

        svc = EnvService(TopoMapWrapper(LineEnv(), line_map), image_encoding="jpeg")
        started = m.decode(svc.handle_reset(reset(5, seed=5)), m.EnvStarted)
        image = started.observation.image
        self.assertEqual((image.encoding, image.width, image.height), (m.JPEG, 4, 3))
        pixels = np.asarray(Image.open(BytesIO(image.data)))
        self.assertEqual(pixels.shape, (3, 4, 3))
        self.assertLessEqual(abs(int(pixels[1, 1, 0]) - 20), 4)


if __name__ == "__main__":
    unittest.main()


class ZenohConfigTest(unittest.TestCase):
    """The session config: a file (as navifleet-ops generates for a secured deployment) with only
    the settings given on the command line replaced."""

    def test_a_config_file_keeps_its_values_unless_replaced(self):
        try:
            import zenoh  # noqa: F401
        except ImportError:
            self.skipTest("eclipse-zenoh is not installed")
        from navifleet_env.server import file_config

        with tempfile.TemporaryDirectory() as d:
            path = os.path.join(d, "node-sim-1.json5")
            with open(path, "w") as f:
                f.write('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:17447"] } }')
            kept = file_config(path)
            self.assertEqual(json.loads(kept.get_json("mode")), "client")
            self.assertEqual(json.loads(kept.get_json("connect/endpoints")), ["tcp/127.0.0.1:17447"])
            replaced = file_config(path, connect=["tcp/127.0.0.1:7447"])
            self.assertEqual(json.loads(replaced.get_json("connect/endpoints")), ["tcp/127.0.0.1:7447"])
            self.assertEqual(json.loads(replaced.get_json("mode")), "client")
