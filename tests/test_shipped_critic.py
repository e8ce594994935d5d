"""The critic that ships with the package: found by name and as the fallback of `latest`, belongs to the
shipped base policy, loads, and carries its provenance and quality figures."""

from __future__ import annotations

import json

import pytest

from qgf_core.paths import resolve_critic, shipped_critic_dir


def test_shipped_critic_is_found_by_name_and_when_no_critic_was_trained(tmp_path):
    said = []
    assert resolve_critic("shipped", tmp_path) == shipped_critic_dir()
    assert resolve_critic("latest", tmp_path, say=said.append) == shipped_critic_dir()
    assert said and "shipped critic" in said[0]


def test_shipped_critic_belongs_to_the_shipped_policy_and_loads():
    import torch

    from qgf_core.critic.artifact import load_critic
    from qgf_core.policy.loading import fingerprint, shipped_policy_dir

    config = json.loads((shipped_critic_dir() / "config.json").read_text())
    assert config["policy"]["fingerprint"] == fingerprint(shipped_policy_dir() / "model.safetensors")
    assert config["finished"] is True and config["policy"]["path"] is None  # no path of the machine that trained it
    provenance = json.loads((shipped_critic_dir() / "provenance.json").read_text())
    assert provenance["command"] and provenance["data"] and provenance["git_commit"]
    quality = config["quality"]
    assert abs(quality["q_terminal_failure"]) < 0.05 and quality["auroc"] > 0.5
    critic = load_critic(shipped_critic_dir(), policy=config["policy"]["fingerprint"])
    n, d = config["token_shape"]
    q = critic(torch.zeros(2, config["state_dim"]), torch.zeros(2, n, d), torch.zeros(2, config["chunk_size"], config["action_dim"]))
    assert q.shape == (2,) and torch.isfinite(q).all()


def test_serve_loads_the_shipped_policy_for_a_critic_trained_elsewhere():
    from qgf_core.serve.configuration_serve import ServeConfig
    from qgf_core.serve.server import _policy_spec

    assert _policy_spec(ServeConfig(critic="shipped"), shipped_critic_dir()) is None  # None: the shipped base policy


def test_a_critic_of_an_unknown_policy_still_needs_policy(tmp_path):
    from qgf_core.errors import QGFError
    from qgf_core.serve.configuration_serve import ServeConfig
    from qgf_core.serve.server import _policy_spec

    other = tmp_path / "critic"
    other.mkdir()
    config = json.loads((shipped_critic_dir() / "config.json").read_text())
    config["policy"] = {"name": "elsewhere", "path": "/nowhere/policy", "fingerprint": "0" * 16}
    (other / "config.json").write_text(json.dumps(config))
    (other / "model.safetensors").write_bytes((shipped_critic_dir() / "model.safetensors").read_bytes())
    with pytest.raises(QGFError, match="--policy"):
        _policy_spec(ServeConfig(critic=str(other)), other)
