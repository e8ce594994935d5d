"""One way to sample a chunk: `qgf record` in process and `qgf serve` over gRPC run the same function
(`FrozenPolicy.sample_chunk`) with the same guidance options, so a served and a local episode with the
same seed are identical, and both store one diagnostics schema.

Real pieces: the tiny SmolVLA (conftest), a small saved critic, a real gRPC server on loopback.
"""

from __future__ import annotations

import numpy as np
import pytest

from qgf_core.guidance.configuration_guidance import GuidanceConfig
from qgf_core.serve import ServeConfig

TASK = "put the water bottle into the box"


@pytest.fixture(scope="module")
def critic_dir(tiny_policy, tmp_path_factory):
    import torch

    from qgf_core.critic.artifact import save_critic

    from qgf_core.critic.configuration_critic import CriticConfig

    from qgf_core.critic.modeling_critic import build_critic

    torch.manual_seed(1)
    p = tiny_policy
    q = build_critic(CriticConfig(arch="mlp", dim_model=16, n_layers=1, token_proj_dim=2, dropout=0.0), p.state_dim, p.token_shape,
                     p.action_dim, p.chunk_size)
    out = tmp_path_factory.mktemp("data") / "critics" / "mlp"
    return save_critic(out, q, state_dim=p.state_dim, action_dim=p.action_dim, chunk_size=p.chunk_size, token_shape=p.token_shape,
                       token_form=p.token_form, policy=p.identity, chunk_file="chunks.h5", chunk_file_sha="0" * 64,
                       selected_epoch=0, val_td_loss=0.0, train={})


@pytest.mark.parametrize("guidance", [GuidanceConfig(beta=0.5), GuidanceConfig(beta=1.0, best_of_n=3), GuidanceConfig(best_of_n=2, best_of_n_guided=False)],
                         ids=["qgf", "best-of-3-guided", "best-of-2-rerank"])
def test_served_and_in_process_chunks_are_the_same_call(tiny_policy, critic_dir, tiny_observation, tmp_path, monkeypatch, guidance):
    from qgf_core.critic.artifact import load_critic
    from qgf_core.policy.frozen import FrozenPolicy
    from qgf_core.rollouts.sources import LocalPolicySource
    from qgf_core.serve.client import RemoteChunkSource
    from qgf_core.serve.server import start_server

    calls = []
    original = FrozenPolicy.sample_chunk

    def counted(self, *args, **kwargs):
        calls.append(kwargs.get("guidance"))
        return original(self, *args, **kwargs)

    monkeypatch.setattr(FrozenPolicy, "sample_chunk", counted)
    config = ServeConfig(port=0, critic=str(critic_dir), guidance=guidance, log_path=tmp_path / "serve.jsonl", log_every=0,
                         device="cpu", noise_seed=11)
    running = start_server(config, say=lambda line: None, frozen=tiny_policy)
    try:
        with RemoteChunkSource(running.address) as remote:
            remote.start_episode(5)
            served = [remote.next_chunk(tiny_observation, TASK) for _ in range(2)]
    finally:
        running.stop()
    local_source = LocalPolicySource(tiny_policy, critic=load_critic(critic_dir, policy=tiny_policy.identity), guidance=guidance, seed=0)
    local_source.start_episode(5)
    local = [local_source.next_chunk(tiny_observation, TASK) for _ in range(2)]

    assert len(calls) == 4 and all(g == guidance for g in calls)  # 2 served + 2 local, all through sample_chunk
    for got, want in zip(served, local):
        np.testing.assert_array_equal(got.chunk, want.chunk)
        np.testing.assert_allclose(got.actions, want.actions, rtol=0, atol=1e-6)
        # One diagnostics schema: the local record's keys all arrive with the served chunk (plus timings).
        assert set(want.diagnostics) <= set(got.diagnostics)
        for key in ("q_unguided", "q_guided", "best_index", "grad_norm", "correction_norm"):
            a, b = got.diagnostics[key], want.diagnostics[key]
            as_array = (lambda v: np.asarray([np.nan if x is None else x for x in (v if isinstance(v, list) else [v])], dtype=float))
            np.testing.assert_allclose(as_array(a), as_array(b), rtol=1e-5, atol=1e-7, err_msg=key)
    if guidance.best_of_n > 1:
        assert len(local[0].diagnostics["best_scores"]) == guidance.best_of_n


def test_noise_scale_widens_the_draw_and_one_is_the_stock_sampler(tiny_policy, tiny_observation):
    import torch

    def draw(scale):
        return tiny_policy.sample_chunk(tiny_observation, torch.Generator().manual_seed(3), noise_scale=scale).chunk

    stock = tiny_policy.predict_chunk(tiny_policy.batch_from_observations(tiny_observation),
                                      noise=tiny_policy.make_noise(1, torch.Generator().manual_seed(3))).chunk[0].numpy()
    np.testing.assert_array_equal(draw(1.0), stock)
    assert not np.array_equal(draw(1.5), stock)
