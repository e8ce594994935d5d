"""The critic that ships with the package: found by name and as the fallback of `latest`, belongs to the
shipped base policy (checked against the policy's own weights, not against its config.json), loads with
that policy's tokens, carries its provenance and quality figures, and every command that runs a critic
finds the policy for it through one resolver (`critic.artifact.policy_for_critic`)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from qgf_core.critic.artifact import policy_for_critic
from qgf_core.errors import QGFError
from qgf_core.paths import resolve_critic, shipped_critic_dir

QGF = Path(sys.executable).parent / "qgf"


def test_shipped_critic_is_found_by_name_and_when_no_critic_was_trained(tmp_path):
    said = []
    assert resolve_critic("shipped", tmp_path) == shipped_critic_dir()
    assert resolve_critic("latest", tmp_path, say=said.append) == shipped_critic_dir()
    assert said and "shipped critic" in said[0]


def test_shipped_critic_belongs_to_the_shipped_policy_and_scores_its_tokens():
    import numpy as np
    import torch

    from qgf_core.critic.artifact import load_critic
    from qgf_core.policy.loading import load_policy

    frozen = load_policy(None, device="cpu")  # the shipped base policy, loaded from its own weights
    config = json.loads((shipped_critic_dir() / "config.json").read_text())
    assert config["finished"] is True and config["policy"]["path"] is None  # no path of the machine that trained it
    provenance = json.loads((shipped_critic_dir() / "provenance.json").read_text())
    assert provenance["command"] and provenance["data"] and provenance["git_commit"]
    quality = config["quality"]
    assert abs(quality["q_terminal_failure"]) < 0.05 and quality["auroc"] > 0.5
    # load_critic refuses a critic whose recorded fingerprint is not that of the loaded policy's weights
    critic = load_critic(shipped_critic_dir(), policy=frozen.identity, token_form=frozen.token_form)
    rng = np.random.default_rng(0)
    observation = {key: rng.integers(0, 256, (64, 64, 3), dtype=np.uint8) for key in frozen.camera_keys}
    observation["observation.state"] = np.zeros(frozen.state_dim, dtype=np.float32)
    batch = frozen.batch_from_observations(observation)
    tokens = frozen.visual_tokens(batch).float()
    assert tuple(tokens.shape[1:]) == tuple(config["token_shape"]) == tuple(frozen.token_shape)
    state = batch["observation.state"].float()
    q = critic(state, tokens, torch.zeros(1, config["chunk_size"], config["action_dim"]))
    assert q.shape == (1,) and torch.isfinite(q).all()


def test_the_shipped_critic_runs_with_the_shipped_policy():
    assert policy_for_critic(None, shipped_critic_dir()) is None  # None: load_policy's shipped base policy
    assert policy_for_critic("some/policy", shipped_critic_dir()) == "some/policy"  # --policy wins (load_critic checks it)
    assert policy_for_critic(None, None) is None and policy_for_critic("p", None) == "p"


def _critic_of(tmp_path: Path, policy: dict) -> Path:
    other = tmp_path / "critic"
    other.mkdir()
    config = json.loads((shipped_critic_dir() / "config.json").read_text())
    config["policy"] = policy
    (other / "config.json").write_text(json.dumps(config))
    (other / "model.safetensors").write_bytes((shipped_critic_dir() / "model.safetensors").read_bytes())
    return other


def test_a_critic_runs_with_the_checkpoint_it_records_when_that_is_here(tmp_path):
    checkpoint = tmp_path / "policy"
    checkpoint.mkdir()
    assert policy_for_critic(None, _critic_of(tmp_path, {"name": "policy", "path": str(checkpoint), "fingerprint": "0" * 16})) == str(checkpoint)


def test_a_critic_of_an_unknown_policy_still_needs_policy(tmp_path):
    other = _critic_of(tmp_path, {"name": "elsewhere", "path": "/nowhere/policy", "fingerprint": "0" * 16})
    with pytest.raises(QGFError, match="--policy"):
        policy_for_critic(None, other)


@pytest.mark.parametrize("args", [["--critic", "shipped"], ["--critic", "latest", "--beta", "2"]])
def test_export_of_the_shipped_critic_runs_as_the_readme_says(tmp_path, args):
    """`qgf export OUT --critic shipped` and `... --critic latest --beta 2` on a machine with no critics of
    its own (issue 28: both exited 2 asking for --policy)."""
    out = tmp_path / "guided"
    result = subprocess.run([str(QGF), "export", str(out), *args, "--data-dir", str(tmp_path / "data"), "--device", "cpu"],
                            capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert result.returncode == 0, result.stdout + result.stderr
    info = json.loads((out / "qgf_export.json").read_text())
    shipped = json.loads((shipped_critic_dir() / "config.json").read_text())
    assert info["policy"]["fingerprint"] == shipped["policy"]["fingerprint"]
    assert info["critic"]["name"] == shipped_critic_dir().name
    config = json.loads((out / "config.json").read_text())
    assert config["type"] == "qgf" and Path(config["critic"]) == shipped_critic_dir().resolve()
    assert ("--beta" not in args) or info["guidance"]["beta"] == 2
