"""Seeded generator of hostile observations for `qgf serve` (tests/test_fuzz_serve.py).

`cases(rng, good, step0)` yields `Case`s: the bytes to send as one observation stream, the family the
case comes from, and whether the server must answer it with a chunk once it lets it in (`must_chunk`:
a structured case that kept must_go=True; byte-level mutations may have flipped must_go). Families:

- "field": a valid TimedObservation with 1-3 of its fields (state values, cameras, task, seed,
  timestamp, timestep, must_go, the observation dict itself) replaced by hostile values, dropped or
  joined by extra keys;
- "valid": in-bounds variations (other number types, tensors, long tasks, seeds) that must be served;
- "bytes": a valid observation pickled at a random protocol, then bit-flipped, truncated, spliced,
  with bytes inserted or deleted;
- "dtype": arrays whose numpy dtype is built from a forged state (flags, sizes, fields, versions);
- "global": pickles that name callables outside the protocol (os.system, eval, numpy.load, ...).
"""

from __future__ import annotations

import math
import pickle
import random
import time
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

TASK = "put the water bottle into the box"
FORBIDDEN_GLOBALS = [("os", "system"), ("builtins", "eval"), ("builtins", "exec"), ("builtins", "getattr"), ("numpy", "load"),
                     ("torch", "load"), ("subprocess", "Popen"), ("posix", "system"), ("builtins", "__import__"),
                     ("numpy.lib.npyio", "load"), ("pickle", "loads"), ("builtins", "open"), ("shutil", "rmtree"),
                     ("torch.storage", "_load_from_bytes"), ("lerobot.async_inference.helpers", "get_logger")]


@dataclass
class Case:
    family: str
    data: bytes
    must_chunk: bool  # the server must produce a chunk if it accepts this case


def hostile_values(side: int) -> list:
    import torch

    return [
        None, True, False, 0, -1, 1.5, float("nan"), float("inf"), -float("inf"), 1e30, 3e38, -1e300, 10**400, 2**63, -(2**70),
        "x", "y" * 20_000, b"\x00\x01", bytearray(b"ab"), [1, 2], (1,), {"a": 1}, {1, 2}, frozenset(), 1 + 2j, OrderedDict(a=1),
        np.float32("nan"), np.float64(1e39), np.int64(-5), np.uint64(2**64 - 1), np.bool_(True), np.complex64(1),
        np.array([]), np.zeros((2, 2)), np.array("s"), np.array([1 + 1j]), np.array([1.0]), np.array(1e30),
        np.zeros((side, side, 3), np.float32), np.zeros((side, side, 3), np.int8), np.zeros((side, side, 4), np.uint8),
        np.zeros((side - 1, side, 3), np.uint8), np.zeros((side, side), np.uint8), np.zeros((side, side, 3), np.uint8)[::2],
        np.full((side, side, 3), 255, np.uint16), np.array([None], dtype=object),
        torch.tensor(1.0), torch.tensor(float("nan")), torch.zeros(side, side, 3, dtype=torch.uint8),
        torch.zeros(side, side, 3, dtype=torch.bfloat16), torch.tensor([1.0, 2.0]), torch.tensor(True),
    ]


def _timed(observation, **fields):
    from lerobot.async_inference.helpers import TimedObservation

    obs = object.__new__(TimedObservation)
    obs.__dict__.update({"timestamp": time.time(), "timestep": 0, "observation": observation, "must_go": True, **fields})
    return obs


class _ForgedDtype:
    """Pickles as numpy.dtype(spec) followed by BUILD with a forged `state`."""

    def __init__(self, spec, state):
        self.spec, self.state = spec, state

    def __reduce__(self):
        return (np.dtype, (self.spec, False, True), self.state)


class _ArrayOf:
    """Pickles as an array of `shape` whose dtype is `dtype` and whose raw bytes are `raw`."""

    def __init__(self, dtype, shape, raw):
        self.dtype, self.shape, self.raw = dtype, shape, raw

    def __reduce__(self):
        try:
            from numpy._core.multiarray import _reconstruct
        except ImportError:
            from numpy.core.multiarray import _reconstruct
        return (_reconstruct, (np.ndarray, (0,), b"b"), (1, self.shape, self.dtype, False, self.raw))


def _forged_dtype(rng: random.Random):
    spec = rng.choice(["u1", "u1", "V4", "f4", "i2", "U1", [("a", "u1")]])
    state = [3, rng.choice(["|", "<", ">", "="]), None, None, None, -1, -1, 0]
    for _ in range(rng.randint(1, 2)):
        k = rng.choice([0, 1, 2, 3, 4, 5, 6, 7, 7, 7])
        state[k] = rng.choice({0: [1, 2, 4, -1], 1: ["?", "x", 0], 2: [(np.dtype("u1"), (4,)), "s"], 3: [("a",), ()],
                               4: [{"a": (np.dtype("u1"), 0)}, {}], 5: [0, 1, 8, 2**31 - 1], 6: [0, 16, 2**20],
                               7: [1, 8, 16, 63, 255, rng.randrange(2**16)]}[k])
    return _ForgedDtype(spec, tuple(state) if rng.random() < 0.95 else state[:5])


def _forbidden_global(rng: random.Random) -> bytes:
    module, name = rng.choice(FORBIDDEN_GLOBALS)
    arg = rng.choice([b"X\x02\x00\x00\x00id", b"N", b"K\x01", b"(t"])
    return b"\x80\x02c" + module.encode() + b"\n" + name.encode() + b"\n" + arg + b"\x85R."


def _mutate_bytes(rng: random.Random, data: bytes) -> bytes:
    data = bytearray(data)
    for _ in range(rng.randint(1, 3)):
        op = rng.randrange(6)
        if not data:
            break
        i = rng.randrange(len(data))
        if op == 0:
            for _ in range(rng.randint(1, 8)):
                j = rng.randrange(len(data))
                data[j] ^= 1 << rng.randrange(8)
        elif op == 1:
            del data[rng.randrange(1, len(data) + 1):]
        elif op == 2:
            data[i:i] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 16)))
        elif op == 3:
            del data[i:i + rng.randint(1, 64)]
        elif op == 4:
            j = rng.randrange(len(data))
            data[i:i] = data[j:j + rng.randint(1, 256)]
        else:
            data[i] = rng.choice(b"cRbs(t.}]qhXKJNe\x80\x85\x86\x87\x88\x89\x8a\x94\x95")
    return bytes(data)


def cases(rng: random.Random, good: dict, step0: int, n: int, side: int):
    """`n` cases; `good` is a raw observation the server accepts (state names -> float, cameras, task)."""
    import torch

    pool = hostile_values(side)
    states = [k for k in good if isinstance(good[k], float)]
    cameras = [k for k in good if isinstance(good[k], np.ndarray)]
    valid_pickle = pickle.dumps(_timed(dict(good), timestep=step0))
    for i in range(n):
        step = step0 + i
        family = rng.choices(["field", "valid", "bytes", "dtype", "global"], weights=[45, 10, 30, 8, 7])[0]
        if family == "field":
            raw, fields, must_go = dict(good), {"timestep": step}, True
            for _ in range(rng.randint(1, 3)):
                what = rng.randrange(9)
                value = rng.choice(pool)
                if what <= 2:
                    raw[rng.choice(states)] = value
                elif what == 3:
                    raw[rng.choice(cameras)] = value
                elif what == 4:
                    raw.pop(rng.choice(states + cameras + ["task"]), None)
                elif what == 5:
                    raw[rng.choice(["task", "qgf.noise_seed", "extra", "observation.state", ""])] = value
                elif what == 6:
                    fields[rng.choice(["timestamp", "timestep"])] = value
                elif what == 7:
                    fields["must_go"] = value
                    must_go = value is True
                else:
                    fields["observation"] = value
            obs = _timed(raw if "observation" not in fields else fields.pop("observation"), **fields)
            yield Case(family, pickle.dumps(obs, protocol=rng.randrange(pickle.HIGHEST_PROTOCOL + 1)), must_go)
        elif family == "valid":
            raw = dict(good)
            name = rng.choice(states)
            raw[name] = rng.choice([np.float32(rng.uniform(-3, 3)), np.int64(rng.randrange(-5, 5)), torch.tensor(rng.uniform(-1, 1)),
                                    rng.uniform(-1e5, 1e5), int(rng.randrange(-100, 100))])
            raw["task"] = rng.choice(["", TASK, "t" * rng.randrange(1, 9_000), "pick the bottle"])
            if rng.random() < 0.5:
                raw["qgf.noise_seed"] = rng.randrange(2**63)
            cam = rng.choice(cameras)
            raw[cam] = torch.from_numpy(good[cam].copy()) if rng.random() < 0.3 else good[cam].copy()
            stamp = rng.choice([time.time(), 0.0, rng.uniform(0, 2.0**32)])
            yield Case(family, pickle.dumps(_timed(raw, timestep=step, timestamp=stamp), protocol=rng.randrange(pickle.HIGHEST_PROTOCOL + 1)), True)
        elif family == "bytes":
            protocol = rng.randrange(pickle.HIGHEST_PROTOCOL + 1)
            base = valid_pickle if protocol == pickle.DEFAULT_PROTOCOL else pickle.dumps(_timed(dict(good), timestep=step), protocol=protocol)
            yield Case(family, _mutate_bytes(rng, base), False)
        elif family == "dtype":  # a camera frame (or state value) whose dtype state is forged
            raw = dict(good)
            cam = rng.choice(cameras)
            raw[cam] = _ArrayOf(_forged_dtype(rng), (side, side, 3), good[cam].tobytes())
            yield Case(family, pickle.dumps(_timed(raw, timestep=step)), True)
        else:
            yield Case(family, _forbidden_global(rng), False)


def is_finite_chunk(timed) -> bool:
    return len(timed) > 0 and all(math.isfinite(float(v)) for a in timed for v in np.asarray(a.get_action()).ravel())
