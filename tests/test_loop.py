"""The deployment loop: guided sessions beside frozen ones in one chunk store, a critic warm-started from
the previous round's, provenance naming every round, and quality figures on guided chunks apart."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
import torch
from chunk_store_factory import POLICY, make_chunk_store
from safetensors.torch import load_file

from qgf_core.chunks.store import open_store
from qgf_core.critic.configuration_critic import CriticConfig, IQLConfig
from qgf_core.critic_training.quality import by_policy, critic_quality
from qgf_core.critic_training.trainer import lineage, train_critic
from qgf_core.errors import QGFError

torch.set_num_threads(1)

TINY = CriticConfig(arch="mlp", dim_model=16, n_layers=1, token_proj_dim=4, zero_init_head=True)
SESSIONS = {
    "frozen-r1": {"condition": "r1-frozen", "critic": None, "beta": None, "episodes": 4},
    "guided-r1": {"condition": "r1-guided", "critic": {"name": "round-0", "fingerprint": "f" * 16}, "beta": 0.25, "episodes": 4},
}


@pytest.fixture(scope="module")
def mixed_store(tmp_path_factory):
    """8 episodes, 2 per scene; in each scene one frozen and one guided episode (as the loop records them)."""
    path = make_chunk_store(tmp_path_factory.mktemp("loop") / "chunks.h5", episodes=8, scene_repeats=2, val_every=2, token_shape=(8, 16))
    with h5py.File(path, "r+") as f:
        names = ["frozen-r1" if e % 2 == 0 else "guided-r1" for e in range(8)]
        del f["episodes/dataset"]
        f["episodes"].create_dataset("dataset", data=np.array(names, dtype=object), dtype=h5py.string_dtype())
        f.attrs["sessions"] = json.dumps(SESSIONS)
    return path


def _train(store, root, name, **iql):
    settings = {"steps": 4, "batch_size": 8, "target": "mc", "select_by": "last", **iql}
    return train_critic(store, root / "critics" / name, root / "runs" / name, TINY, IQLConfig(**settings), device="cpu",
                        show_progress=False).critic_dir


def test_the_store_tells_guided_episodes_from_frozen_ones(mixed_store):
    with open_store(mixed_store) as store:
        assert store.sessions() == SESSIONS
        assert store.episode_guided().tolist() == [False, True] * 4


def test_round_two_starts_from_round_one_and_names_both_rounds(mixed_store, tmp_path):
    first = _train(mixed_store, tmp_path, "round-1")
    second = _train(mixed_store, tmp_path, "round-2", init_from=str(first), lr=0.0)  # lr 0: the start is all there is
    a, b = load_file(str(first / "model.safetensors")), load_file(str(second / "model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    config = json.loads((second / "config.json").read_text())
    rounds = config["lineage"]
    assert [r["round"] for r in rounds] == [0, 1] and rounds[1]["init_from"] == "round-1"
    assert rounds[1]["sessions"]["guided-r1"]["critic"]["name"] == "round-0" and rounds[1]["sessions"]["frozen-r1"]["critic"] is None
    assert config["train"]["init_from"] == str(first)


def test_init_from_refuses_another_architecture(mixed_store, tmp_path):
    first = _train(mixed_store, tmp_path, "round-1")
    other = CriticConfig(arch="mlp", dim_model=32, n_layers=1, token_proj_dim=4)
    with pytest.raises(QGFError, match="another architecture"):
        train_critic(mixed_store, tmp_path / "critics" / "x", tmp_path / "runs" / "x", other,
                     IQLConfig(steps=2, batch_size=8, target="mc", init_from=str(first)), device="cpu", show_progress=False)


def test_quality_reports_guided_chunks_apart(mixed_store, tmp_path):
    critic = _train(mixed_store, tmp_path, "round-1")
    figures = critic_quality(critic, mixed_store)
    by = figures["by_policy"]
    assert set(by) == {"frozen", "guided", "mixed_first_chunks"}
    assert by["frozen"]["chunks"] + by["guided"]["chunks"] == figures["val_chunks"]


def test_by_policy_figures_by_hand():
    """Two scenes, each with a frozen and a guided first chunk from one observation: Q ranks the guided
    success above the frozen failure in scene A and gets scene B wrong."""
    q = np.array([0.2, 0.9, 0.8, 1.4])
    success = np.array([False, True, True, False])
    guided = np.array([False, True, False, True])
    phase = np.zeros(4, int)
    keys = [b"A", b"A", b"B", b"B"]
    out = by_policy(q, success, np.where(success, 1.0, 0.0), phase, guided, keys)
    assert out["guided"]["q_above_1"] == 0.5 and out["frozen"]["q_above_1"] == 0.0
    assert out["guided"]["first_chunk_success"] == 0.5
    assert out["mixed_first_chunks"]["same_obs_rank_accuracy"] == 0.5 and out["mixed_first_chunks"]["same_obs_pick_success"] == 0.5


def test_lineage_of_a_first_round_names_its_sessions_only():
    rounds = lineage(None, SESSIONS)
    assert rounds == [{"round": 0, "init_from": None, "sessions": SESSIONS}]
