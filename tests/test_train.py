"""`qgf train` end to end on small synthetic chunk stores: dataset, selection, determinism, resume, CLI."""

from __future__ import annotations

import json
import subprocess
import sys

import h5py
import numpy as np
import pytest
import torch
from chunk_store_factory import POLICY, make_chunk_store
from safetensors.torch import load_file

from qgf_core.chunks.dataset import ChunkDataset
from qgf_core.chunks.schema import TRAIN, VAL
from qgf_core.critic import trainer
from qgf_core.critic.artifact import load_critic
from qgf_core.critic.configuration_critic import CriticConfig, IQLConfig
from qgf_core.critic.trainer import load_run_state, train_critic
from qgf_core.errors import QGFError

torch.set_num_threads(1)

TINY = CriticConfig(dim_model=16, n_layers=1, n_heads=2, dim_feedforward=32)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return make_chunk_store(tmp_path_factory.mktemp("store") / "chunks.h5", episodes=6, token_shape=(8, 16))


def _train(store, root, name="c", epochs=2, members=1, resume=False, seed=0):
    return train_critic(
        store, root / "critics" / name, root / "runs" / name, TINY,
        IQLConfig(epochs=epochs, members=members, seed=seed), device="cpu", resume=resume, show_progress=False,
    )


def _weights(directory):
    return load_file(str(directory / "model.safetensors"))


# --- dataset ---------------------------------------------------------------------------------------

def test_dataset_gives_iql_transitions_with_float32_tokens(store):
    train, val = ChunkDataset(store, TRAIN), ChunkDataset(store, VAL)
    assert len(train) == 4 * 5 and len(val) == 2 * 5  # 6 episodes (every 3rd in validation), 5 chunks each
    item = train[1]
    assert item["tokens"].dtype == torch.float32 and item["tokens"].shape == (8, 16)
    assert item["actions"].shape == (50, 8) and item["state"].shape == (8,)
    with h5py.File(store, "r") as f:
        rows = np.flatnonzero(f["chunks/split"][:] == TRAIN)
        row = rows[1]
        frame, next_frame = f["chunks/frame"][row], f["chunks/next_frame"][row]
        assert np.array_equal(item["tokens"].numpy(), f["tokens"][frame].astype(np.float32))
        assert np.array_equal(item["next_tokens"].numpy(), f["tokens"][next_frame].astype(np.float32))
        assert np.array_equal(item["next_state"].numpy(), f["frames/state"][next_frame])
        assert np.array_equal(item["actions"].numpy(), f["chunks/actions"][row])
    batch = train.__getitems__([3, 1, 1, 4])  # unsorted with repeats: one HDF5 selection per batch
    assert torch.equal(batch["tokens"][1], item["tokens"]) and torch.equal(batch["tokens"][2], item["tokens"])
    assert batch["tokens"].shape == (4, 8, 16) and batch["terminal"].tolist() == [1.0, 0.0, 0.0, 1.0]  # chunks at frames 75, 100 end the episode
    handle = train._file
    train[0]
    assert train._file is handle  # one open file per process, not one per item
    # A DataLoader worker opens its own handle (h5py handles must not cross a fork) and reads the same data.
    loader = torch.utils.data.DataLoader(torch.utils.data.Subset(train, [3, 1]), batch_size=2, num_workers=1, collate_fn=train.collate)
    (from_worker,) = list(loader)
    assert torch.equal(from_worker["tokens"], train.__getitems__([3, 1])["tokens"])


def test_missing_tokens_ask_for_extract(tmp_path):
    path = make_chunk_store(tmp_path / "no-tokens.h5", with_tokens=False)
    with pytest.raises(QGFError, match="qgf extract"):
        ChunkDataset(path)
    partial = make_chunk_store(tmp_path / "partial.h5", tokens_done=False)
    with pytest.raises(QGFError, match="qgf extract"):
        ChunkDataset(partial)
    other = make_chunk_store(tmp_path / "other.h5", token_policy={**POLICY, "fingerprint": "ffffffffffffffff"})
    with pytest.raises(QGFError, match="qgf extract"):
        ChunkDataset(other)


# --- training --------------------------------------------------------------------------------------

def test_train_writes_the_contracted_artifact(store, tmp_path):
    result = _train(store, tmp_path, members=2)
    critic_dir = tmp_path / "critics" / "c"
    assert sorted(p.name for p in critic_dir.iterdir()) == ["config.json", "curves.csv", "curves.png", "model.safetensors"]
    config = json.loads((critic_dir / "config.json").read_text())
    assert config["members"] == 2 and config["token_shape"] == [8, 16] and config["policy"] == POLICY
    assert config["token_form"] == "connector-unscaled" and config["selected_epoch"] == result.selected_epoch
    # No value model and no target critic in the deployed weights; the run directory holds them.
    assert all(key.startswith(("members.0.", "members.1.")) for key in _weights(critic_dir))
    assert set(load_run_state(tmp_path / "runs" / "c")["members"][0]) == {"q", "q_target", "v", "q_opt", "v_opt"}
    critic = load_critic(critic_dir, policy=POLICY, token_form="connector-unscaled")
    batch = ChunkDataset(store, VAL).__getitems__([0, 1, 2])
    assert critic(batch["state"], batch["tokens"], batch["actions"]).shape == (3, 2)
    header = (critic_dir / "curves.csv").read_text().splitlines()[0].split(",")
    assert header[:4] == ["epoch", "train_q_loss", "train_v_loss", "val_td_loss"] and "val_td_loss_1" in header


def test_selection_picks_the_epoch_with_the_lowest_validation_td_loss(store, tmp_path, monkeypatch):
    result = _train(store, tmp_path, name="real", epochs=3)
    losses = [row["val_td_loss"] for row in result.curves]
    assert result.selected_epoch == 1 + int(np.argmin(losses)) and result.val_td_loss == min(losses)

    # Force a known curve (epoch 2 best) and check that epoch 2's weights are the ones deployed.
    fixed = iter([0.5, 0.2, 0.3])
    monkeypatch.setattr(trainer, "validation_td_loss", lambda *a, **k: next(fixed))
    forced = _train(store, tmp_path, name="forced", epochs=3)
    assert forced.selected_epoch == 2 and forced.val_td_loss == 0.2
    monkeypatch.undo()
    two_epochs = _train(store, tmp_path, name="two", epochs=2)
    deployed, epoch2 = _weights(forced.critic_dir), _weights(two_epochs.critic_dir)
    assert all(torch.equal(deployed[k], epoch2[k]) for k in epoch2)
    config = json.loads((forced.critic_dir / "config.json").read_text())
    assert config["selected_epoch"] == 2 and config["val_td_loss"] == 0.2


def test_deterministic_for_a_seed_on_cpu(store, tmp_path):
    a, b = _train(store, tmp_path, name="a", epochs=1), _train(store, tmp_path, name="b", epochs=1)
    wa, wb = _weights(a.critic_dir), _weights(b.critic_dir)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    c = _train(store, tmp_path, name="c1", epochs=1, seed=1)
    assert not all(torch.equal(wa[k], _weights(c.critic_dir)[k]) for k in wa)


def test_resume_after_interruption_continues_from_the_last_finished_epoch(store, tmp_path, monkeypatch):
    straight = _train(store, tmp_path, name="straight", epochs=3)

    from qgf_core.critic import iql

    real_step, calls = iql.iql_step, {"n": 0}
    steps_per_epoch = -(-len(ChunkDataset(store, TRAIN)) // 16)

    def interrupted(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == steps_per_epoch + 1:  # first step of epoch 2
            raise KeyboardInterrupt
        return real_step(*args, **kwargs)

    monkeypatch.setattr(iql, "iql_step", interrupted)
    with pytest.raises(KeyboardInterrupt):
        _train(store, tmp_path, name="cut", epochs=3)
    monkeypatch.undo()
    assert load_run_state(tmp_path / "runs" / "cut")["epoch"] == 1

    resumed = _train(store, tmp_path, name="cut", epochs=3, resume=True)
    assert [row["epoch"] for row in resumed.curves] == [1, 2, 3]
    a, b = load_run_state(tmp_path / "runs" / "straight"), load_run_state(tmp_path / "runs" / "cut")
    for part in ("q", "q_target", "v"):
        assert all(torch.equal(a["members"][0][part][k], b["members"][0][part][k]) for k in a["members"][0][part]), part
    assert [r["val_td_loss"] for r in a["curves"]] == [r["val_td_loss"] for r in b["curves"]]
    assert resumed.selected_epoch == straight.selected_epoch


def test_existing_run_is_never_overwritten(store, tmp_path):
    _train(store, tmp_path, name="once", epochs=1)
    with pytest.raises(QGFError, match="--resume"):
        _train(store, tmp_path, name="once", epochs=1)
    with pytest.raises(QGFError, match="larger --epochs"):
        _train(store, tmp_path, name="once", epochs=1, resume=True)
    with pytest.raises(QGFError, match="Nothing to resume"):
        _train(store, tmp_path, name="never", epochs=1, resume=True)


# --- CLI -------------------------------------------------------------------------------------------

def test_cli_trains_and_refuses_a_store_without_tokens(store, tmp_path):
    from typer.testing import CliRunner

    from qgf_cli.main import app

    base = ["train", "--data-dir", str(tmp_path), "--device", "cpu", "--dim-model", "16", "--layers", "1", "--heads", "2"]
    result = CliRunner().invoke(app, [*base, str(store), "--epochs", "1", "--name", "cli", "--members", "2"])
    assert result.exit_code == 0, result.output
    assert "epoch 1 selected" in " ".join(result.output.split())
    assert json.loads((tmp_path / "critics" / "cli" / "config.json").read_text())["members"] == 2

    bare = make_chunk_store(tmp_path / "bare.h5", with_tokens=False)
    result = CliRunner().invoke(app, [*base, str(bare), "--name", "bare"])
    assert isinstance(result.exception, QGFError) and "qgf extract" in str(result.exception)
    assert not (tmp_path / "critics" / "bare").exists()


@pytest.mark.slow
def test_cli_missing_tokens_is_one_red_line_and_exit_2(tmp_path):
    bare = make_chunk_store(tmp_path / "bare.h5", with_tokens=False)
    env = {"HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"}
    result = subprocess.run([sys.executable, "-m", "qgf_cli", "train", str(bare), "--data-dir", str(tmp_path)],
                            capture_output=True, text=True, timeout=300, env=env)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "Error:" in result.stderr and "qgf extract" in " ".join(result.stderr.split())


@pytest.mark.slow
def test_trains_on_a_store_made_by_align_and_extract(tmp_path):
    """End to end with the real writers: tiny LeRobotDataset -> align -> extract (tiny SmolVLA) -> train -> load."""
    from recording_factory import make_recording, stats_policy_dir

    from qgf_core.chunks.align import align
    from qgf_core.chunks.extract import extract
    from qgf_core.policy import load_policy

    policy = load_policy(stats_policy_dir(tmp_path / "policy"), device="cpu")
    raw = make_recording(tmp_path / "raw" / "session_x", [(60, "success"), (40, "failure"), (50, "timeout"), (60, "success")],
                         policy=policy.identity, replan_every=10, hw=(64, 64))
    store = align([raw], tmp_path / "chunks.h5", val_episodes=1).out
    extract(store, policy, batch_size=8, device="cpu")
    result = train_critic(store, tmp_path / "critics" / "e2e", tmp_path / "runs" / "e2e", TINY, IQLConfig(epochs=1),
                          device="cpu", show_progress=False)
    critic = load_critic(result.critic_dir, policy=policy.identity, token_form=policy.token_form)
    assert tuple(critic.qgf_config["token_shape"]) == tuple(policy.token_shape)
    batch = ChunkDataset(store, VAL).__getitems__([0, 1])
    assert critic(batch["state"], batch["tokens"], batch["actions"]).shape == (2,)
