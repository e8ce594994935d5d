"""The QGF guided sampler inside the tiny SmolVLA's real lerobot sampler (issue 3's "Must show")."""

from __future__ import annotations

import math

import numpy as np
import pytest

from qgf_core.errors import QGFError
from qgf_core.guidance.configuration_guidance import GuidanceConfig

B = 2


@pytest.fixture(scope="module")
def setup(tiny_policy):
    import torch

    rng = np.random.default_rng(5)
    obs = [
        {**{k: rng.integers(0, 256, (64, 64, 3), dtype=np.uint8) for k in tiny_policy.camera_keys},
         "observation.state": rng.normal(size=8).astype(np.float32)}
        for _ in range(B)
    ]
    batch = tiny_policy.batch_from_observations(obs)
    noise = tiny_policy.make_noise(B, torch.Generator().manual_seed(11))
    target = torch.linspace(-1.0, 1.0, 50 * 8).reshape(1, 50, 8)  # a* (broadcast over rows)
    return tiny_policy, batch, noise, target


def _dist(chunk, target):
    return ((chunk - target) ** 2).sum(dim=(1, 2))


def _toward(target):
    return lambda s, z, a: -((a - target) ** 2).sum(dim=(1, 2))


def test_guidance_moves_toward_a_star_monotonically_in_beta(setup):
    policy, batch, noise, target = setup
    unguided = policy.predict_chunk(batch, noise=noise).chunk
    dists = [_dist(unguided, target)]
    for beta in (8.0, 2.0, 0.5):
        out = policy.predict_chunk(batch, noise=noise, guidance=GuidanceConfig(beta=beta), critic=_toward(target))
        dists.append(_dist(out.chunk, target))
        # Q of the returned chunk is what the critic says, and it beats the unguided one.
        assert (out.diagnostics.q_guided > out.diagnostics.q_unguided).all()
    d = np.stack([x.numpy() for x in dists])
    assert (np.diff(d, axis=0) < 0).all(), d


def test_positive_square_critic_moves_away(setup):
    policy, batch, noise, target = setup
    unguided = policy.predict_chunk(batch, noise=noise).chunk
    away = policy.predict_chunk(batch, noise=noise, guidance=GuidanceConfig(beta=1.0),
                                critic=lambda s, z, a: ((a - target) ** 2).sum(dim=(1, 2))).chunk
    assert (_dist(away, target) > _dist(unguided, target)).all()


def test_sign_linear_critic_moves_along_its_gradient(setup):
    """Q = <c, a>: grad is c, so with lerobot's t 1 -> 0 (dt < 0) the chunk must move along +c."""
    import torch

    policy, batch, noise, _ = setup
    c = torch.randn(1, 50, 8, generator=torch.Generator().manual_seed(2))
    unguided = policy.predict_chunk(batch, noise=noise).chunk
    out = policy.predict_chunk(batch, noise=noise, guidance=GuidanceConfig(beta=1.0), critic=lambda s, z, a: (a * c).sum(dim=(1, 2)))
    assert ((out.chunk - unguided) * c).sum(dim=(1, 2)).gt(0).all()


def test_off_or_infinite_beta_is_bit_identical_to_stock_lerobot(setup):
    import torch
    from lerobot.policies.smolvla.modeling_smolvla import VLAFlowMatching

    from qgf_core.guidance.modeling_guidance import GuidedVLAFlowMatching

    policy, batch, noise, target = setup
    model = policy.policy.model
    model.__class__ = VLAFlowMatching  # lerobot exactly as shipped, same weights
    try:
        stock = policy.policy.predict_action_chunk(batch, noise=noise.clone())
    finally:
        model.__class__ = GuidedVLAFlowMatching
    for cfg in (GuidanceConfig(enabled=False), GuidanceConfig(beta=float("inf")), GuidanceConfig(enabled=False, best_of_n=4)):
        out = policy.predict_chunk(batch, noise=noise, guidance=cfg, critic=_toward(target))
        assert torch.equal(out.chunk, stock)
        assert out.diagnostics.guided is False and out.diagnostics.q_guided is None
        torch.testing.assert_close(out.diagnostics.q_unguided, _toward(target)(None, None, stock))
    assert torch.equal(policy.predict_chunk(batch, noise=noise).chunk, stock)


def test_q_unguided_matches_a_separate_unguided_run(setup):
    import torch

    policy, batch, noise, target = setup
    critic = _toward(target)
    out = policy.predict_chunk(batch, noise=noise, guidance=GuidanceConfig(beta=2.0), critic=critic)
    separate = policy.predict_chunk(batch, noise=noise).chunk
    torch.testing.assert_close(out.diagnostics.q_unguided, critic(None, None, separate), rtol=1e-5, atol=1e-4)
    off = policy.predict_chunk(batch, noise=noise, guidance=GuidanceConfig(beta=2.0, diagnose_unguided=False), critic=critic)
    assert off.diagnostics.q_unguided is None
    torch.testing.assert_close(off.chunk, out.chunk, rtol=1e-5, atol=1e-5)


def test_clipping_bounds_the_applied_correction(setup):
    import torch

    from qgf_core.guidance.modeling_guidance import clip_per_sample

    policy, batch, noise, _ = setup
    c = torch.randn(1, 50, 8, generator=torch.Generator().manual_seed(4))
    steep = lambda s, z, a: 1e3 * (a * c).sum(dim=(1, 2))  # noqa: E731  gradient norm ~ 2e4
    beta = 2.0
    out = policy.predict_chunk(batch, noise=noise, guidance=GuidanceConfig(beta=beta, clip_norm=1.0), critic=steep)
    d = out.diagnostics
    assert d.grad_norm.min() > 1e3 and d.clipped.all()
    assert (d.correction_norm <= 1.0 / beta + 1e-5).all() and (d.correction_norm > 0.99 / beta).all()
    loose = policy.predict_chunk(batch, noise=noise, guidance=GuidanceConfig(beta=beta, clip_norm=None), critic=steep)
    assert not loose.diagnostics.clipped.any() and loose.diagnostics.correction_norm.min() > 100
    # The pure function: per-sample over the whole chunk, direction kept, small gradients untouched.
    g = torch.stack([torch.full((50, 8), 3.0), torch.full((50, 8), 1e-3)])
    clipped, norm, fired = clip_per_sample(g, 1.0)
    torch.testing.assert_close(clipped.flatten(1).norm(dim=1), torch.tensor([1.0, norm[1].item()]))
    assert fired.tolist() == [True, False] and torch.equal(clipped[1], g[1])


def test_gate_scales_the_step_by_ensemble_disagreement(setup):
    import torch

    policy, batch, noise, target = setup
    spread = torch.tensor([-1.0, 0.0, 1.0])  # members differ by a constant: sigma_Q = sqrt(2/3) * s

    def ensemble(s):
        return lambda st, z, a: _toward(target)(st, z, a)[:, None] + s * spread

    sigma = math.sqrt(2 / 3) * 0.5
    cfg = GuidanceConfig(beta=2.0, gate=True, gate_alpha=1.0, gate_m_min=0.1)
    out = policy.predict_chunk(batch, noise=noise, guidance=cfg, critic=ensemble(0.5))
    torch.testing.assert_close(out.diagnostics.gate_m, torch.full((10, B), math.exp(-sigma)))
    torch.testing.assert_close(out.diagnostics.correction_norm, torch.full((10, B), math.exp(-sigma) / 2.0))
    assert out.diagnostics.q_members.shape == (B, 3)
    # Strong disagreement: m falls to m_min.
    far = policy.predict_chunk(batch, noise=noise, guidance=cfg, critic=ensemble(100.0))
    torch.testing.assert_close(far.diagnostics.gate_m, torch.full((10, B), 0.1))
    # Members that agree: m = 1 and the same chunk as one member (mean of equal gradients).
    same = policy.predict_chunk(batch, noise=noise, guidance=cfg, critic=ensemble(0.0))
    single = policy.predict_chunk(batch, noise=noise, guidance=GuidanceConfig(beta=2.0), critic=_toward(target))
    torch.testing.assert_close(same.chunk, single.chunk, rtol=1e-5, atol=1e-5)
    # m_min = 0 and huge disagreement: no guidance at all.
    shut = policy.predict_chunk(batch, noise=noise, guidance=GuidanceConfig(beta=2.0, gate=True, gate_m_min=0.0), critic=ensemble(1e3))
    torch.testing.assert_close(shut.chunk, policy.predict_chunk(batch, noise=noise).chunk, rtol=1e-5, atol=1e-5)


def test_ensemble_aggregation_mean_minus_std():
    import torch

    from qgf_core.guidance.modeling_guidance import aggregate, gate_factor

    q = torch.tensor([[1.0, 2.0, 3.0], [5.0, 5.0, 5.0]])
    cfg = GuidanceConfig(ensemble_aggregation="mean_minus_std", ensemble_std_k=2.0)
    torch.testing.assert_close(aggregate(q, cfg), torch.tensor([2.0 - 2.0 * math.sqrt(2 / 3), 5.0]))
    torch.testing.assert_close(aggregate(q, GuidanceConfig()), torch.tensor([2.0, 5.0]))
    gate = GuidanceConfig(gate=True, gate_alpha=3.0, gate_m_min=0.05)
    torch.testing.assert_close(gate_factor(q, gate), torch.tensor([max(0.05, math.exp(-3.0 * math.sqrt(2 / 3))), 1.0]))


@pytest.mark.parametrize("guided", [False, True])
def test_best_of_n_returns_the_critic_favourite(setup, guided):
    import torch

    policy, batch, _, target = setup
    n = 4
    critic = _toward(target)
    noise = policy.make_noise(B * n, torch.Generator().manual_seed(9))
    cfg = GuidanceConfig(beta=2.0, best_of_n=n, best_of_n_guided=guided)
    out = policy.predict_chunk(batch, noise=noise, guidance=cfg, critic=critic)
    d = out.diagnostics
    assert d.best_scores.shape == (B, n) and out.chunk.shape == (B, 50, 8) and out.tokens.shape == (B, 128, 64)
    torch.testing.assert_close(d.q_guided, d.best_scores.max(dim=1).values)
    torch.testing.assert_close(critic(None, None, out.chunk), d.q_guided, rtol=1e-5, atol=1e-4)
    assert torch.equal(out.noise, noise.view(B, n, 50, 32)[torch.arange(B), d.best_index])
    # The winner is what N = 1 gives with the winner's noise (same guidance setting).
    one = GuidanceConfig(beta=2.0 if guided else float("inf"))
    again = policy.predict_chunk(batch, noise=out.noise, guidance=one, critic=critic)
    torch.testing.assert_close(again.chunk, out.chunk, rtol=1e-4, atol=1e-4)
    assert d.guided is guided
    if not guided:  # plain candidate 0 is the unguided reference, so no extra row was sampled
        torch.testing.assert_close(d.q_unguided, d.best_scores[:, 0])


@pytest.mark.parametrize("diagnose", [False, True])
def test_best_of_n_runs_the_prefix_once_per_observation(setup, monkeypatch, diagnose):
    """The VLM prefix pass (images, language, state) is shared by all candidate rows: its batch is B, not B * N."""
    import torch

    policy, batch, _, target = setup
    n = 4
    vlm_with_expert = policy.policy.model.vlm_with_expert
    forward = vlm_with_expert.forward
    prefix_batches, suffix_batches = [], []

    def spy(*args, **kwargs):
        prefix, suffix = kwargs["inputs_embeds"]
        (prefix_batches if prefix is not None else suffix_batches).append((prefix if prefix is not None else suffix).shape[0])
        return forward(*args, **kwargs)

    monkeypatch.setattr(vlm_with_expert, "forward", spy)
    noise = policy.make_noise(B * n, torch.Generator().manual_seed(3))
    cfg = GuidanceConfig(beta=2.0, best_of_n=n, diagnose_unguided=diagnose)
    policy.predict_chunk(batch, noise=noise, guidance=cfg, critic=_toward(target))
    rows = B * n + (B if diagnose else 0)  # guided candidates, plus the unguided reference rows
    assert prefix_batches == [B]
    assert suffix_batches == [rows] * policy.policy.config.num_steps


def test_last_k_steps_guides_only_the_final_steps(setup):
    import torch

    policy, batch, noise, target = setup
    out = policy.predict_chunk(batch, noise=noise, guidance=GuidanceConfig(beta=2.0, last_k_steps=3), critic=_toward(target))
    d = out.diagnostics
    assert d.guided_steps == [False] * 7 + [True] * 3
    assert torch.isnan(d.grad_norm[:7]).all() and (d.correction_norm[:7] == 0).all() and (d.correction_norm[7:] > 0).all()
    unguided = policy.predict_chunk(batch, noise=noise).chunk
    full = policy.predict_chunk(batch, noise=noise, guidance=GuidanceConfig(beta=2.0), critic=_toward(target)).chunk
    assert (_dist(full, target) < _dist(out.chunk, target)).all() and (_dist(out.chunk, target) < _dist(unguided, target)).all()


def test_policy_weights_untouched_and_critic_never_in_the_policy(setup, tmp_path):
    import torch
    from torch import nn

    from qgf_core.policy.loading import fingerprint

    policy, batch, noise, _ = setup

    class TokenCritic(nn.Module):  # uses s, z and a, with trainable parameters of its own
        def __init__(self):
            super().__init__()
            self.s = nn.Linear(8, 1)
            self.z = nn.Linear(64, 1)
            self.a = nn.Linear(8, 1)

        def forward(self, s, z, a):
            return self.s(s)[:, 0] + self.z(z).mean(dim=(1, 2)) + self.a(a).sum(dim=(1, 2))

    critic = TokenCritic()
    before = {k: v.clone() for k, v in policy.policy.state_dict().items()}
    out = policy.predict_chunk(batch, guidance=GuidanceConfig(beta=0.5, best_of_n=2), critic=critic,
                               generator=torch.Generator().manual_seed(0))
    assert out.diagnostics.guided
    after = policy.policy.state_dict()
    assert before.keys() == after.keys()
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert all(p.grad is None and not p.requires_grad for p in policy.policy.parameters())
    assert all(p.grad is None for p in critic.parameters())  # gradient taken wrt a_hat only
    assert not any(m is critic for m in policy.policy.modules())
    assert "_qgf_run" not in policy.policy.model.__dict__
    policy.policy.save_pretrained(tmp_path)
    assert fingerprint(tmp_path / "model.safetensors") == policy.identity["fingerprint"]


def test_config_validation_and_round_trip():
    with pytest.raises(QGFError, match="beta"):
        GuidanceConfig(beta=0.0)
    with pytest.raises(QGFError, match="ensemble_aggregation"):
        GuidanceConfig(ensemble_aggregation="max")
    with pytest.raises(QGFError, match="best_of_n"):
        GuidanceConfig(best_of_n=0)
    cfg = GuidanceConfig(beta=float("inf"), gate=True)
    assert cfg.to_dict()["beta"] == "inf" and GuidanceConfig.from_dict(cfg.to_dict()) == cfg
    assert not cfg.corrects_velocity and GuidanceConfig().corrects_velocity


def test_condition_tags_tell_the_kinds_of_guidance_apart():
    # `qgf report` groups by condition: each kind of guidance needs its own default tag.
    tags = {
        GuidanceConfig(beta=2.0).condition_tag(),
        GuidanceConfig(beta=2.0, best_of_n=64).condition_tag(),
        GuidanceConfig(beta=2.0, best_of_n=64, best_of_n_guided=False).condition_tag(),
        GuidanceConfig(beta=0.5).condition_tag(),
        GuidanceConfig(beta=2.0, gate=True).condition_tag(),
    }
    assert tags == {"qgf-beta2", "qgf-beta2-best-of-64", "best-of-64-rerank", "qgf-beta0.5", "qgf-beta2-gated"}
    # beta = inf does not correct the velocity: best-of-N then re-ranks plain samples
    assert GuidanceConfig(beta=float("inf"), best_of_n=8).condition_tag() == "best-of-8-rerank"
