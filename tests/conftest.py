"""Shared fixtures. Heavy imports (torch, lerobot) happen inside fixtures, only for tests that use them.

`tiny_policy_dir`: a tiny SmolVLA checkpoint (random weights, unit statistics) built once per session,
offline. `tiny_policy`: that checkpoint loaded as a `qgf_core.policy.frozen.FrozenPolicy` on CPU.
`tiny_observation`: one raw observation (uint8 64x64 images per camera, robot-unit state).
"""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # tests never reach the hub


@pytest.fixture(scope="session")
def tiny_policy_dir(tmp_path_factory):
    import torch

    torch.set_num_threads(1)
    from qgf_core.policy.tiny import build_tiny_policy

    return build_tiny_policy(tmp_path_factory.mktemp("tiny_policy") / "tiny_smolvla", seed=0)


@pytest.fixture(scope="session")
def tiny_policy(tiny_policy_dir):
    from qgf_core.policy.loading import load_policy

    return load_policy(tiny_policy_dir, device="cpu")


@pytest.fixture
def tiny_observation():
    import numpy as np

    rng = np.random.default_rng(0)
    obs = {f"observation.images.{cam}": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8) for cam in ("body", "wrist")}
    obs["observation.state"] = rng.normal(size=8).astype(np.float32)
    return obs
