"""The critic and value Transformers, the ensemble, and the deployed artifact (save, load, refuse)."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file

from qgf_core.critic.artifact import critic_identity, load_critic, save_critic
from qgf_core.critic.configuration_critic import CriticConfig
from qgf_core.critic.modeling_critic import ChunkCritic, CriticEnsemble, ValueModel, build_critic, build_value
from qgf_core.errors import IncompatibleCritic, QGFError

torch.set_num_threads(1)

TINY = CriticConfig(dim_model=16, n_layers=1, n_heads=2, dim_feedforward=32)
POLICY = {"name": "tiny", "path": "/x/tiny", "fingerprint": "aaaaaaaaaaaaaaaa"}
S, N, D, T, A = 8, 6, 12, 50, 8


def _inputs(batch: int = 3, n: int = N, d: int = D, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(batch, S, generator=g), torch.randn(batch, n, d, generator=g), torch.randn(batch, T, A, generator=g)


def _save(tmp_path, critic, name="c", policy=POLICY, token_shape=(N, D)):
    return save_critic(
        tmp_path / name,
        critic,
        state_dim=S,
        action_dim=A,
        chunk_size=T,
        token_shape=token_shape,
        token_form="connector-unscaled",
        policy=policy,
        chunk_file="/data/chunks.h5",
        chunk_file_sha="0" * 64,
        selected_epoch=3,
        val_td_loss=0.01,
        train={"lr": 3e-4},
    )


def test_paper_size_critic_shapes_and_defaults():
    config = CriticConfig()
    assert (config.n_layers, config.dim_model, config.n_heads, config.dropout) == (3, 256, 4, 0.1)
    torch.manual_seed(0)
    q = build_critic(config, S, (128, 960), A, T)
    v = build_value(config, S, (128, 960))
    assert isinstance(q.encoder, torch.nn.TransformerEncoder) and len(q.encoder.layers) == 3
    assert q.encoder.layers[0].self_attn.num_heads == 4 and q.encoder.layers[0].self_attn.embed_dim == 256
    assert q.position.shape == (1, 1 + 1 + 128 + 50, 256)  # CLS, state, 128 visual, 50 action slots
    assert v.position.shape == (1, 1 + 1 + 128, 256)
    state, tokens, actions = _inputs(2, 128, 960)
    q.eval(), v.eval()
    with torch.no_grad():
        assert q(state, tokens.half(), actions).shape == (2,)  # float16 tokens from the store are accepted
        assert v(state, tokens).shape == (2,)
        ensemble = CriticEnsemble([q, q])
        assert ensemble(state, tokens, actions).shape == (2, 2)


def test_dropout_only_in_training_mode():
    torch.manual_seed(0)
    q = build_critic(CriticConfig(dim_model=16, n_layers=1, n_heads=2, dim_feedforward=32, dropout=0.5), S, (N, D), A, T)
    state, tokens, actions = _inputs()
    q.train()
    assert not torch.equal(q(state, tokens, actions), q(state, tokens, actions))
    q.eval()
    assert torch.equal(q(state, tokens, actions), q(state, tokens, actions))


def test_wrong_shapes_are_named():
    q = build_critic(TINY, S, (N, D), A, T)
    state, tokens, actions = _inputs()
    with pytest.raises(ValueError, match="tokens"):
        q(state, tokens[:, :-1], actions)
    with pytest.raises(ValueError, match="actions"):
        q(state, tokens, actions[:, :10])


def test_saved_critic_reloads_with_identical_outputs_and_is_frozen(tmp_path):
    torch.manual_seed(0)
    q = build_critic(TINY, S, (N, D), A, T).eval()
    directory = _save(tmp_path, q)
    loaded = load_critic(directory, policy=POLICY, token_form="connector-unscaled")
    assert isinstance(loaded, ChunkCritic) and not loaded.training
    assert all(not p.requires_grad for p in loaded.parameters())
    assert loaded.qgf_config["selected_epoch"] == 3 and loaded.qgf_config["members"] == 1
    state, tokens, actions = _inputs()
    with torch.no_grad():
        assert torch.equal(loaded(state, tokens, actions), q(state, tokens, actions))
    # What guidance needs: a gradient with respect to the actions through the frozen critic.
    actions = actions.clone().requires_grad_(True)
    with torch.enable_grad():
        loaded(state, tokens, actions).sum().backward()
    assert actions.grad is not None and actions.grad.abs().sum() > 0


def test_ensemble_reloads_as_one_k_headed_critic(tmp_path):
    torch.manual_seed(0)
    members = [build_critic(TINY, S, (N, D), A, T).eval() for _ in range(3)]
    ensemble = CriticEnsemble(members)
    loaded = load_critic(_save(tmp_path, ensemble))
    assert isinstance(loaded, CriticEnsemble) and loaded.num_members == 3
    state, tokens, actions = _inputs()
    with torch.no_grad():
        out = loaded(state, tokens, actions)
        assert out.shape == (3, 3)
        assert torch.equal(out, ensemble(state, tokens, actions))
        assert not torch.equal(out[:, 0], out[:, 1])  # members are distinct


def test_deployed_artifact_holds_only_critic_members(tmp_path):
    torch.manual_seed(0)
    ensemble = CriticEnsemble([build_critic(TINY, S, (N, D), A, T) for _ in range(2)])
    directory = _save(tmp_path, ensemble)
    keys = set(load_file(str(directory / "model.safetensors")))
    assert keys == set(ensemble.state_dict())
    assert all(k.startswith(("members.0.", "members.1.")) for k in keys)
    # Exactly the critic members: no value model, no target critic, nothing else.
    tensors = load_file(str(directory / "model.safetensors"))
    assert tensors["members.0.position"].shape[1] == 1 + 1 + N + T  # a Q sequence (V has no action slots)
    config = json.loads((directory / "config.json").read_text())
    for field in ("format", "version", "architecture", "members", "state_dim", "action_dim", "chunk_size", "token_shape",
                  "token_form", "policy", "chunk_file", "chunk_file_sha", "selected_epoch", "val_td_loss", "train",
                  "created_at", "qgf_version"):
        assert field in config, field
    assert config["token_shape"] == [N, D] and config["members"] == 2


def test_refuses_a_critic_of_another_policy_or_token_form(tmp_path):
    directory = _save(tmp_path, build_critic(TINY, S, (N, D), A, T))
    other = {**POLICY, "name": "other", "fingerprint": "bbbbbbbbbbbbbbbb"}
    with pytest.raises(IncompatibleCritic, match="fingerprint") as info:
        load_critic(directory, policy=other)
    assert "\n" not in str(info.value)
    with pytest.raises(IncompatibleCritic, match="token"):
        load_critic(directory, policy=POLICY, token_form="connector-scaled")
    # The same policy at another path matches: identities compare fingerprints, not paths.
    load_critic(directory, policy={**POLICY, "path": "/elsewhere/tiny"})
    load_critic(directory, policy=POLICY["fingerprint"])


def test_not_a_critic_directory_is_one_clear_error(tmp_path):
    with pytest.raises(QGFError, match="qgf train"):
        load_critic(tmp_path)


def test_critic_identity(tmp_path):
    directory = _save(tmp_path, build_critic(TINY, S, (N, D), A, T))
    identity = critic_identity(directory)
    assert identity["name"] == "c" and len(identity["fingerprint"]) == 16
    assert identity["policy_fingerprint"] == POLICY["fingerprint"] and identity["selected_epoch"] == 3


def test_value_model_has_no_action_tokens():
    v = build_value(TINY, S, (N, D))
    assert isinstance(v, ValueModel) and not hasattr(v, "action_proj")
