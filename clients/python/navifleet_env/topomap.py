"""Topological-map tasks: the map images (start to goal) and the goal that the navifleet policy
navigates by, attached to any image-observation Gymnasium environment.

:class:`TopoMapWrapper` is a thin ``gymnasium.Wrapper``: on ``reset`` it asks a map factory (or
a NoMaD map folder, ``0.png … N.png``) for the episode's :class:`TopoMap` and puts it in
``info["topomap"]``, where :class:`navifleet_env.EnvServer` takes it from; on every ``step`` it
measures the distance to the goal (when the goal's position and the robot's pose are known) and
ends the episode as a success within ``goal_radius_m``.
"""

import math
import os
from dataclasses import dataclass
from typing import Callable, List, Optional, Sequence, Tuple

import gymnasium
import numpy as np


@dataclass
class TopoMap:
    """A route's topological map."""

    #: Node images from start to goal, each ``H×W×3`` uint8, all of one size.
    images: List[np.ndarray]
    #: Each node's (x, y) in the odometry frame, when known (evaluation then measures the
    #: localisation error and can place the robot at the true node).
    positions: Optional[Sequence[Tuple[float, float]]] = None
    #: The goal's index into ``images`` (default: the last node).
    goal_node: Optional[int] = None
    #: The goal's (x, y) (default: the goal node's position, when known).
    goal_position: Optional[Tuple[float, float]] = None
    #: Names the route (recorded as the episode's ``world_id``).
    map_id: str = "map"
    #: The world the route is in.
    world_id: str = "world"

    def goal_index(self):
        return len(self.images) - 1 if self.goal_node is None else int(self.goal_node)

    def goal_xy(self):
        if self.goal_position is not None:
            return (float(self.goal_position[0]), float(self.goal_position[1]))
        if self.positions is not None:
            x, y = self.positions[self.goal_index()]
            return (float(x), float(y))
        return None

    def check(self):
        """Raises ``ValueError`` unless the map is usable."""
        if not self.images:
            raise ValueError("the topological map has no nodes")
        shape = np.asarray(self.images[0]).shape
        for i, im in enumerate(self.images):
            a = np.asarray(im)
            if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3 or a.shape != shape:
                raise ValueError(f"map node {i} is {a.dtype} {a.shape}; every node must be uint8 {shape} (H, W, 3)")
        if self.positions is not None and len(self.positions) != len(self.images):
            raise ValueError(f"{len(self.positions)} positions for {len(self.images)} map nodes")
        if not 0 <= self.goal_index() < len(self.images):
            raise ValueError(f"goal node {self.goal_index()} is not one of the {len(self.images)} nodes")


def load_folder(folder, map_id=None, world_id="world"):
    """A NoMaD-layout map folder (``0.png``, ``1.png``, … with no gaps) as a :class:`TopoMap`."""
    from PIL import Image

    names = [n for n in os.listdir(folder) if n.endswith(".png") and n[:-4].isdigit()]
    indices = sorted(int(n[:-4]) for n in names)
    if not indices or indices != list(range(len(indices))):
        raise ValueError(f"{folder}: expected 0.png … N.png without gaps, found {sorted(names)[:8]}")
    images = [np.asarray(Image.open(os.path.join(folder, f"{i}.png")).convert("RGB")) for i in indices]
    return TopoMap(images=images, map_id=map_id or os.path.basename(os.path.normpath(folder)), world_id=world_id)


def pose_of(obs, info, key="pose"):
    """(x, y, yaw) from ``info[key]`` or a dict observation's ``obs[key]``; ``None`` if neither."""
    for source in (info, obs if isinstance(obs, dict) else None):
        if isinstance(source, dict) and key in source:
            p = np.asarray(source[key], dtype=np.float64).reshape(-1)
            if p.size >= 3:
                return (float(p[0]), float(p[1]), float(p[2]))
            raise ValueError(f"pose {key!r} has {p.size} values, expected (x, y, yaw)")
    return None


class TopoMapWrapper(gymnasium.Wrapper):
    """A topological-map task around ``env`` (see the module docs).

    ``make_map(env, obs, info, options) -> TopoMap`` builds the episode's map after the inner
    reset (``options`` are the reset's: ``scene``, ``world_seed``, ``task`` from the client);
    ``folder`` instead loads one fixed NoMaD map. With ``goal_radius_m`` set and the goal's
    position known, a step that ends within that distance of the goal terminates the episode
    with ``info["is_success"] = True``; every step reports ``info["goal_distance_m"]``.
    """

    def __init__(self, env, make_map: Optional[Callable] = None, *, folder=None, goal_radius_m=None,
                 pose_key="pose"):
        super().__init__(env)
        if (make_map is None) == (folder is None):
            raise ValueError("give exactly one of make_map or folder")
        if folder is not None:
            fixed = load_folder(folder)
            make_map = lambda env, obs, info, options: fixed  # noqa: E731
        self._make_map = make_map
        self.goal_radius_m = goal_radius_m
        self.pose_key = pose_key
        self.topomap = None

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        info = dict(info)
        topomap = self._make_map(self.env, obs, info, dict(options or {}))
        if not isinstance(topomap, TopoMap):
            raise TypeError(f"make_map returned {type(topomap).__name__}, not a TopoMap")
        topomap.check()
        self.topomap = topomap
        info["topomap"] = topomap
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info = dict(info)
        goal = self.topomap.goal_xy() if self.topomap is not None else None
        pose = pose_of(obs, info, self.pose_key)
        if goal is not None and pose is not None:
            d = math.hypot(pose[0] - goal[0], pose[1] - goal[1])
            info["goal_distance_m"] = d
            if self.goal_radius_m is not None and d <= self.goal_radius_m:
                terminated = True
                info["is_success"] = True
        return obs, reward, terminated, truncated, info
