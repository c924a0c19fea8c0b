"""Reads a navifleet `export-torch` file with the safetensors package (the reader the official
code's `safetensors.torch.load_file` is built on) and checks it against the state dict it came
from: same keys, float32, same shapes and values. Prints `ok <n>`.

usage: read_torch_export.py EXPORTED ORIGINAL
"""
import sys

import numpy as np
from safetensors.numpy import load_file

exported, original = load_file(sys.argv[1]), load_file(sys.argv[2])
assert set(exported) == set(original), sorted(set(exported) ^ set(original))[:5]
for key, ours in exported.items():
    theirs = original[key]
    assert ours.dtype == np.float32, (key, ours.dtype)
    assert ours.shape == theirs.shape, (key, ours.shape, theirs.shape)
    assert np.array_equal(ours.view(np.uint32), theirs.view(np.uint32)), key
print("ok", len(exported))
