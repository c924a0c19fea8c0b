"""Serving a Gymnasium environment over the navifleet environment protocol.

:class:`EnvService` is the protocol without I/O: request bytes in, reply bytes out, one episode
at a time, idempotent for repeated requests (a client retries when a reply is lost).
:class:`EnvServer` puts it on Zenoh: queryables on ``nf/<deployment>/env/<env>/reset`` and
``.../act``.

What the environment must give (``gymnasium.Env``):

* an observation that is an ``H×W×3`` uint8 image, or a dict holding one under ``image_key``;
* the robot's pose (x, y, yaw) in ``info[pose_key]`` or a dict observation's ``obs[pose_key]``;
* a topological map in the reset's ``info["topomap"]`` (wrap the environment in
  :class:`navifleet_env.TopoMapWrapper`);
* optionally ``info["time_s"]`` (else steps / control rate), ``info["collided"]``,
  ``info["is_success"]`` and ``info["termination"]`` (``stuck``, ``cancelled``, ...).

Actions arrive as a 2-vector, ``(v, ω)`` for ``action="velocity"`` or the waypoint ``(x, y)`` for
``action="waypoint"``, as ``np.float32``, unless ``to_env_action`` converts them otherwise.
Reset passes the client's task as ``env.reset(seed=task.seed, options={"scene", "world_seed",
"task"})``; a task the environment cannot run should raise :class:`TaskError`.
"""

import io
import json
import math
import threading

import numpy as np

from . import keys, messages as m
from .codec import DecodeError
from .topomap import TopoMap, pose_of

_RESERVED_INFO = {"topomap", "time_s", "is_success", "collided", "termination"}


class TaskError(ValueError):
    """Raised by an environment's ``reset`` for a task it cannot set up (answered ``BadTask``)."""


class EnvService:
    """The environment protocol around one Gymnasium environment, without I/O (module docs)."""

    def __init__(self, env, *, control_rate_hz=4.0, max_v=0.3, max_w=0.4, action="velocity",
                 image_encoding="jpeg", jpeg_quality=90, image_key="image", pose_key="pose",
                 to_env_action=None, episode_log=None):
        if action not in m.ACTION_KINDS:
            raise ValueError(f"action must be one of {m.ACTION_KINDS}, not {action!r}")
        if image_encoding not in m.IMAGE_ENCODINGS:
            raise ValueError(f"image_encoding must be one of {m.IMAGE_ENCODINGS}, not {image_encoding!r}")
        for name, v in (("control_rate_hz", control_rate_hz), ("max_v", max_v), ("max_w", max_w)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and positive, not {v}")
        self.env = env
        self.rate = float(control_rate_hz)
        self.max_v, self.max_w = float(max_v), float(max_w)
        self.action = m.ACTION_KINDS.index(action)
        self.encoding = m.IMAGE_ENCODINGS.index(image_encoding)
        self.jpeg_quality = int(jpeg_quality)
        self.image_key, self.pose_key = image_key, pose_key
        self.to_env_action = to_env_action or (lambda a: np.array([a.a, a.b], dtype=np.float32))
        self.episode_log = episode_log
        self.lock = threading.Lock()
        self._episode = None  # the running (or last) episode's record

    # ---- conversions ---------------------------------------------------------------------

    def image(self, array, what):
        a = np.asarray(array)
        if a.ndim == 3 and a.shape[2] == 4:
            a = a[:, :, :3]
        if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3:
            raise ValueError(f"{what} is {a.dtype} {a.shape}, not an H×W×3 uint8 image")
        h, w = a.shape[:2]
        if self.encoding == m.RGB8:
            return m.EnvImage(m.RGB8, w, h, np.ascontiguousarray(a).tobytes())
        from PIL import Image

        out = io.BytesIO()
        Image.fromarray(a, "RGB").save(out, format="JPEG", quality=self.jpeg_quality)
        return m.EnvImage(m.JPEG, w, h, out.getvalue())

    def observation(self, obs, info, steps):
        frame = obs[self.image_key] if isinstance(obs, dict) else obs
        pose = pose_of(obs, info, self.pose_key)
        if pose is None:
            raise ValueError(f"no pose: put (x, y, yaw) in info[{self.pose_key!r}] or obs[{self.pose_key!r}]")
        t = float(info.get("time_s", steps / self.rate))
        return m.EnvObservation(self.image(frame, "the observation"), m.EnvPose(*pose), t)

    @staticmethod
    def info_entries(info, extra=()):
        out = list(extra)
        for k in sorted(info):
            v = info[k]
            if k in _RESERVED_INFO or not isinstance(k, str) or not 0 < len(k.encode()) <= m.MAX_ENV_INFO_KEY:
                continue
            if isinstance(v, (bool, int, float, str, np.generic)):
                text = str(v.item() if isinstance(v, np.generic) else v)
                out.append(m.EnvInfoEntry(k, text.encode()[:m.MAX_NAME_LEN].decode("utf-8", "ignore")))
        return out[:m.MAX_ENV_INFO]

    # ---- requests ------------------------------------------------------------------------

    def _refuse(self, episode, kind, message):
        text = message.encode()[:m.MAX_ENV_MESSAGE].decode("utf-8", "ignore")
        return m.encode(m.EnvRefusal(episode, kind, text))

    def handle_reset(self, payload):
        """Reply bytes to a reset query's payload."""
        with self.lock:
            try:
                req = m.decode(payload or b"", m.EnvReset)
            except DecodeError as e:
                return self._refuse(0, m.BAD_REQUEST, f"cannot decode the EnvReset: {e}")
            ep = self._episode
            if ep is not None and ep["episode"] == req.episode:
                return ep["started"]
            self._finish_log()
            task = req.task
            options = {"scene": task.scene, "world_seed": task.world_seed, "task": task.task}
            try:
                obs, info = self.env.reset(seed=task.seed, options=options)
                topomap = info.get("topomap")
                if not isinstance(topomap, TopoMap):
                    raise TaskError("the environment gives no topological map: wrap it in "
                                    "navifleet_env.TopoMapWrapper (info['topomap'])")
                started = self._started(req.episode, topomap, obs, info)
            except TaskError as e:
                return self._refuse(req.episode, m.BAD_TASK, str(e))
            except Exception as e:  # the simulator's own failure
                return self._refuse(req.episode, m.FAILED, f"reset failed: {type(e).__name__}: {e}")
            first = started.observation.pose
            self._episode = {"episode": req.episode, "started": m.encode(started), "step": 0, "last": None,
                             "done": None, "record": {"episode": req.episode, "task": vars(task).copy(),
                                                      "actions": [], "poses": [[first.x, first.y, first.yaw]],
                                                      "steps": 0, "done": None, "success": False,
                                                      "collisions": 0}}
            return self._episode["started"]

    def _started(self, episode, topomap, obs, info):
        topomap.check()
        positions = topomap.positions or [None] * len(topomap.images)
        nodes = [m.EnvMapNode(self.image(im, f"map node {i}"), None if p is None else (float(p[0]), float(p[1])))
                 for i, (im, p) in enumerate(zip(topomap.images, positions))]
        return m.EnvStarted(
            episode=episode, map_id=str(topomap.map_id), world_id=str(topomap.world_id), action=self.action,
            control_rate_hz=self.rate, max_v=self.max_v, max_w=self.max_w, map=nodes,
            goal_node=topomap.goal_index(), goal_position=topomap.goal_xy(),
            observation=self.observation(obs, info, 0), info=self.info_entries(info))

    def handle_act(self, payload):
        """Reply bytes to an act query's payload."""
        with self.lock:
            try:
                req = m.decode(payload or b"", m.EnvAct)
            except DecodeError as e:
                return self._refuse(0, m.BAD_REQUEST, f"cannot decode the EnvAct: {e}")
            ep = self._episode
            if ep is None or ep["episode"] != req.episode:
                return self._refuse(req.episode, m.NOT_RUNNING, f"episode {req.episode} is not running")
            if req.step == ep["step"] and ep["last"] is not None:
                return ep["last"]  # a retry: the same reply, not a second step
            if ep["done"] is not None:
                return self._refuse(req.episode, m.NOT_RUNNING, f"episode {req.episode} is over")
            if req.step != ep["step"] + 1:
                return self._refuse(req.episode, m.NOT_RUNNING,
                                    f"step {req.step} out of order: the last step was {ep['step']}")
            if req.action.kind != self.action:
                return self._refuse(req.episode, m.BAD_REQUEST,
                                    f"this environment takes {m.ACTION_KINDS[self.action]} actions, "
                                    f"not {m.ACTION_KINDS[req.action.kind]}")
            try:
                obs, reward, terminated, truncated, info = self.env.step(self.to_env_action(req.action))
                success = bool(info.get("is_success", False))
                done = None
                if terminated and success:
                    done = m.TERMINATIONS.index("goal_reached")
                elif truncated:
                    done = m.TERMINATIONS.index("timeout")
                elif terminated:
                    named = info.get("termination")
                    done = m.TERMINATIONS.index(named if named in m.TERMINATIONS else "failed")
                reply = m.EnvStep(req.episode, req.step, self.observation(obs, info, req.step),
                                  bool(info.get("collided", False)), success, done,
                                  self.info_entries(info, [m.EnvInfoEntry("reward", repr(float(reward)))]))
                data = m.encode(reply)
            except Exception as e:
                return self._refuse(req.episode, m.FAILED, f"step failed: {type(e).__name__}: {e}")
            rec = ep["record"]
            rec["actions"].append([m.ACTION_KINDS[req.action.kind], req.action.a, req.action.b])
            p = reply.observation.pose
            rec["poses"].append([p.x, p.y, p.yaw])
            rec["steps"] = req.step
            rec["collisions"] += int(reply.collided)
            rec["success"] = success
            ep.update(step=req.step, last=data, done=done)
            if done is not None:
                rec["done"] = m.TERMINATIONS[done]
                self._finish_log()
            return data

    def _finish_log(self):
        """Appends the episode's record to the episode log (once), when there is one."""
        ep = self._episode
        if ep is None or ep.get("logged") or self.episode_log is None:
            return
        ep["logged"] = True
        with open(self.episode_log, "a", encoding="utf-8") as f:
            f.write(json.dumps(ep["record"]) + "\n")

    def close(self):
        with self.lock:
            self._finish_log()


class EnvServer:
    """An :class:`EnvService` on Zenoh: queryables on ``env/<env>/reset`` and ``env/<env>/act``
    of ``deployment``, in ``session``. ``close()`` (or leaving a ``with`` block) undeclares them."""

    def __init__(self, session, service, *, deployment="dev", env_id="sim-1"):
        self.service = service
        self.reset_key = keys.env_reset(deployment, env_id)
        self.act_key = keys.env_act(deployment, env_id)
        self.queries = 0
        self._queryables = [
            session.declare_queryable(self.reset_key, self._handler(service.handle_reset)),
            session.declare_queryable(self.act_key, self._handler(service.handle_act)),
        ]

    def _handler(self, handle):
        def on_query(query):
            try:
                self.queries += 1
                payload = query.payload.to_bytes() if query.payload is not None else b""
                query.reply(query.key_expr, handle(payload))
            except Exception as e:  # never leave a client waiting for its timeout
                try:
                    query.reply_err(f"environment server error: {type(e).__name__}: {e}")
                except Exception:
                    pass
            finally:
                query.drop()
        return on_query

    def close(self):
        for q in self._queryables:
            q.undeclare()
        self._queryables = []
        self.service.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def zenoh_config(connect=("tcp/127.0.0.1:7447",), listen=("tcp/127.0.0.1:0",), mode="peer"):
    """A Zenoh config like navifleet's defaults (``protocol/src/network.rs``): a peer on
    loopback, multicast scouting off, gossip on."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    if mode != "client":
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "true")
    return conf


def file_config(path, connect=None, listen=None, mode=None):
    """The Zenoh config in ``path`` (on a deployment with mTLS and access control, the
    ``node-<env-id>.json5`` that ``navifleet-ops zenoh-config`` generates for an
    ``[[environments]]`` entry), with only the settings given here replacing the file's."""
    import zenoh

    conf = zenoh.Config.from_file(str(path))
    if mode is not None:
        conf.insert_json5("mode", json.dumps(mode))
    if listen is not None:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect is not None:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return conf


def serve_forever(env, *, deployment="dev", env_id="sim-1", config=None, stop=None, ready=None, **service_args):
    """Serves ``env`` until ``stop`` (a ``threading.Event``) is set; calls ``ready(server)`` once
    the queryables are declared."""
    import zenoh

    service = EnvService(env, **service_args)
    stop = stop or threading.Event()
    with zenoh.open(config or zenoh_config()) as session:
        with EnvServer(session, service, deployment=deployment, env_id=env_id) as server:
            if ready is not None:
                ready(server)
            while not stop.wait(0.2):
                pass
