"""The shipped base policy: packaged with qgf, loads offline from any install location, acts in the simulator."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import qgf_core

SHIPPED = Path(qgf_core.__file__).parent / "assets" / "base_policy"


def test_shipped_checkpoint_is_small_and_says_how_it_was_made():
    assert (SHIPPED / "model.safetensors").exists(), "no shipped base policy in qgf_core/assets/base_policy"
    size = sum(p.stat().st_size for p in SHIPPED.rglob("*") if p.is_file())
    assert size < 5_000_000, f"shipped policy is {size / 1e6:.1f} MB; keep it a few MB"
    provenance = json.loads((SHIPPED / "qgf_base_policy.json").read_text())
    assert provenance["command"].startswith("qgf sim train-base")
    assert provenance["demos"]["episodes"] > 0 and provenance["train"]["seed"] is not None
    text = "".join(p.read_text() for p in SHIPPED.rglob("*.json"))
    assert "/work/" not in text and "/tmp/" not in text and "/root/" not in text, "machine paths baked into the checkpoint"


def test_package_data_ships_the_assets():
    import tomllib

    pyproject = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())
    globs = pyproject["tool"]["setuptools"]["package-data"]["qgf_core"]
    assert any(g.startswith("assets/") for g in globs)


def test_loads_offline_from_a_copied_install_and_produces_a_chunk_for_a_sim_observation(tmp_path):
    # A copy of the installed package somewhere else stands in for another install location.
    site = tmp_path / "site"
    shutil.copytree(Path(qgf_core.__file__).parent, site / "qgf_core", ignore=shutil.ignore_patterns("__pycache__"))
    script = """
import numpy as np, torch, qgf_core
from qgf_core.policy.loading import load_policy
from qgf_core.sim.configuration_sim import SimConfig, TASK
from qgf_core.sim.env import BottleToBoxEnv
assert qgf_core.__file__.startswith(SITE), qgf_core.__file__
policy = load_policy(None, device="cpu")
env = BottleToBoxEnv(SimConfig())
obs, _ = env.reset(seed=0)
batch = policy.batch_from_observations({"observation.images.body": obs["pixels"]["body"],
    "observation.images.wrist": obs["pixels"]["wrist"], "observation.state": obs["agent_pos"]}, TASK)
result = policy.predict_chunk(batch, noise=policy.make_noise(1, torch.Generator().manual_seed(0)))
actions = policy.unnormalize_actions(result.chunk)[0].numpy()
env.close()
assert result.chunk.shape == (1, 50, 8), result.chunk.shape
assert np.isfinite(actions).all()
# it acts sensibly: the first actions are joint targets near the current joints, not garbage
assert np.abs(actions[0, :7] - obs["agent_pos"][:7]).max() < 0.5, actions[0]
print("ok", policy.identity["fingerprint"])
"""
    env = {**os.environ, "PYTHONPATH": str(site), "HF_HUB_OFFLINE": "1", "SITE": str(site)}
    result = subprocess.run([sys.executable, "-c", f"import os; SITE = os.environ['SITE']\n{script}"],
                            capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.startswith("ok ")
