#!/usr/bin/env python3
"""A small Gymnasium environment for the environment-protocol tests: a kinematic unicycle in a
walled room, seen through a 64x48 first-person camera (a ray cast of the four walls, each its own
colour with vertical stripes along it, so the view changes with the pose). Written for the tests,
independent of navifleet's simulator.

`make_env(**kwargs)` wraps it with navifleet_env.TopoMapWrapper: the map of each episode is the
straight route from the start pose, `route_m` metres ahead, with a node every `node_spacing_m`
rendered at its pose; an episode succeeds within `goal_radius_m` of the goal and is truncated
after `max_steps` steps. The reset's options choose the task: `scene` and `world_seed` the wall
palette, `seed` the start pose. With `action="waypoint"` (serve it with `--action waypoint`) a
step takes the waypoint (x forward, y left, metres) and the room's own controller turns it into
the period's (v, ω): a robot that tracks waypoints itself.

    python -m navifleet_env --env tests-py/gym_corridor.py:make_env --env-id corridor
"""

import math

import gymnasium
import numpy as np

from navifleet_env import TaskError, TopoMap, TopoMapWrapper


class RoomEnv(gymnasium.Env):
    metadata = {"render_modes": []}

    def __init__(self, width=64, height=48, room=(12.0, 10.0), control_hz=4.0, max_v=0.3, max_w=0.4,
                 max_steps=40, fov_deg=90.0, action="velocity"):
        self.w, self.h = int(width), int(height)
        self.room = (float(room[0]), float(room[1]))
        self.dt = 1.0 / float(control_hz)
        self.max_v, self.max_w = float(max_v), float(max_w)
        self.max_steps = int(max_steps)
        self.fov = math.radians(fov_deg)
        self.observation_space = gymnasium.spaces.Dict(
            {"image": gymnasium.spaces.Box(0, 255, (self.h, self.w, 3), np.uint8)})
        if action not in ("velocity", "waypoint"):
            raise ValueError(f"action {action!r}: velocity or waypoint")
        self.action = action
        if action == "velocity":
            self.action_space = gymnasium.spaces.Box(np.array([0.0, -self.max_w], np.float32),
                                                     np.array([self.max_v, self.max_w], np.float32))
        else:
            self.action_space = gymnasium.spaces.Box(-10.0, 10.0, (2,), np.float32)
        self.palette = np.zeros((4, 3))
        self.pose = np.zeros(3)
        self.steps = 0

    def render_at(self, x, y, yaw):
        """The camera image at (x, y, yaw): H x W x 3 uint8."""
        angles = yaw + self.fov * (0.5 - (np.arange(self.w) + 0.5) / self.w)
        dx, dy = np.cos(angles), np.sin(angles)
        big = 1e9
        with np.errstate(divide="ignore", invalid="ignore"):
            tx = np.where(dx > 0, (self.room[0] - x) / dx, np.where(dx < 0, -x / dx, big))
            ty = np.where(dy > 0, (self.room[1] - y) / dy, np.where(dy < 0, -y / dy, big))
        hit_x = tx < ty
        t = np.maximum(np.minimum(tx, ty), 0.05)
        wall = np.where(hit_x, np.where(dx > 0, 0, 1), np.where(dy > 0, 2, 3))
        along = np.where(hit_x, y + t * dy, x + t * dx)
        shade = np.where((np.floor(along / 0.5) % 2) == 0, 1.0, 0.6)
        colours = self.palette[wall] * shade[:, None]
        half = np.clip(self.h * 0.6 / t, 1, self.h / 2)
        rows = np.abs(np.arange(self.h)[:, None] + 0.5 - self.h / 2)
        img = np.where((rows <= half[None, :])[:, :, None], colours[None, :, :],
                       np.where((np.arange(self.h)[:, None] < self.h / 2)[:, :, None], 200.0, 60.0))
        return np.clip(img, 0, 255).astype(np.uint8)

    def _obs(self):
        return {"image": self.render_at(*self.pose)}

    def _info(self, collided=False):
        return {"pose": tuple(float(v) for v in self.pose), "time_s": self.steps * self.dt, "collided": collided}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        options = options or {}
        if options.get("task", "basic") != "basic":
            raise TaskError(f"unknown task {options.get('task')!r} (this room only has 'basic')")
        scene = str(options.get("scene", "room"))
        rng = np.random.default_rng([int(options.get("world_seed", 0)), sum(scene.encode())])
        self.palette = rng.uniform(40, 255, (4, 3))
        x = self.room[0] / 2 + self.np_random.uniform(-0.5, 0.5)
        y = self.room[1] / 2 + self.np_random.uniform(-0.5, 0.5)
        self.pose = np.array([x, y, self.np_random.uniform(-math.pi, math.pi)])
        self.steps = 0
        return self._obs(), self._info()

    def track(self, waypoint):
        """The (v, ω) that heads for `waypoint` (robot frame) within one period: turn towards it,
        drive its distance, slower the more it is off to the side, never backwards."""
        x, y = float(waypoint[0]), float(waypoint[1])
        bearing = math.atan2(y, x)
        w = bearing / self.dt
        v = math.hypot(x, y) / self.dt * max(0.0, math.cos(bearing))
        return v, w

    def step(self, action):
        v, w = self.track(action) if self.action == "waypoint" else (action[0], action[1])
        v = float(np.clip(v, 0.0, self.max_v))
        w = float(np.clip(w, -self.max_w, self.max_w))
        x, y, yaw = self.pose
        mid = yaw + w * self.dt / 2
        nx, ny = x + v * self.dt * math.cos(mid), y + v * self.dt * math.sin(mid)
        margin = 0.2
        collided = not (margin <= nx <= self.room[0] - margin and margin <= ny <= self.room[1] - margin)
        if collided:
            nx, ny = x, y
        self.pose = np.array([nx, ny, yaw + w * self.dt])
        self.steps += 1
        truncated = self.steps >= self.max_steps
        return self._obs(), 0.0, False, truncated, self._info(collided)


def route_map(route_m, node_spacing_m):
    def make(env, obs, info, options):
        x, y, yaw = info["pose"]
        n = int(round(route_m / node_spacing_m)) + 1
        positions = [(x + i * node_spacing_m * math.cos(yaw), y + i * node_spacing_m * math.sin(yaw))
                     for i in range(n)]
        images = [env.render_at(px, py, yaw) for px, py in positions]
        world = f"room-{options.get('scene', 'room')}-w{options.get('world_seed', 0)}"
        return TopoMap(images=images, positions=positions, map_id=f"{world}-{options.get('task', 'basic')}",
                       world_id=world)
    return make


def make_env(route_m=3.0, node_spacing_m=0.25, goal_radius_m=0.3, **room):
    return TopoMapWrapper(RoomEnv(**room), route_map(route_m, node_spacing_m), goal_radius_m=goal_radius_m)
