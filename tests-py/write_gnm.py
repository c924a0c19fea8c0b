#!/usr/bin/env python3
"""Writes GNM-style traj_data.pkl files the way the visualnav-transformer processing scripts do.

Usage: write_gnm.py DATA_FOLDER

DATA_FOLDER holds trajectory folders that already contain 0.jpg .. (T-1).jpg (the Rust test
writes them; numpy cannot encode JPEG). For each folder this writes traj_data.pkl with
numpy arrays `position` (T, 2) and `yaw` (T,) or (T, 1), varying dtype, memory order and
pickle protocol by folder name, plus DATA_FOLDER/expected.json with the exact float64
values the importer must produce.
"""
import json
import os
import pickle
import sys

import numpy as np

# folder name -> (dtype, yaw shape, pickle protocol, fortran-ordered position, extra keys)
CASES = {
    "traj_f64_flat": (np.float64, "flat", 4, False, True),
    "traj_f32_col": (np.float32, "col", 2, False, False),
    "traj_f64_col_p5": (np.float64, "col", 5, False, False),
    "traj_f32_flat_fortran_p3": (np.float32, "flat", 3, True, False),
}


def trajectory(t_len, phase):
    # A robot driving 0.25 m per step while turning 0.1 rad per step.
    yaw = phase + 0.1 * np.arange(t_len)
    step = np.stack([np.cos(yaw), np.sin(yaw)], axis=1) * 0.25
    pos = np.cumsum(step, axis=0) - step[0] + np.array([3.0, -1.5])
    return pos, yaw


def main():
    root = sys.argv[1]
    expected = {}
    for i, (name, (dtype, yshape, proto, fortran, extra)) in enumerate(sorted(CASES.items())):
        folder = os.path.join(root, name)
        t_len = len([f for f in os.listdir(folder) if f.endswith(".jpg")])
        pos, yaw = trajectory(t_len, 0.3 * i)
        pos = pos.astype(dtype)
        yaw = yaw.astype(dtype)
        if fortran:
            pos = np.asfortranarray(pos)
        if yshape == "col":
            yaw = yaw.reshape(-1, 1)
        data = {"position": pos, "yaw": yaw}
        if extra:
            data["notes"] = ["processed", {"rate": 4.0}, (1, 2)]
            data["scale"] = np.float64(0.25)
        with open(os.path.join(folder, "traj_data.pkl"), "wb") as f:
            pickle.dump(data, f, protocol=proto)
        expected[name] = {
            "position": pos.astype(np.float64).tolist(),
            "yaw": yaw.astype(np.float64).reshape(-1).tolist(),
        }
    with open(os.path.join(root, "expected.json"), "w") as f:
        json.dump(expected, f)
    print(f"write_gnm.py: wrote {len(CASES)} trajectories")


if __name__ == "__main__":
    main()
