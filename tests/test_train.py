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

from qgf_core.chunks.dataset import ChunkDataset, TransitionView
from qgf_core.chunks.schema import TRAIN, VAL
from qgf_core.critic.artifact import load_critic
from qgf_core.critic.configuration_critic import CriticConfig, IQLConfig
from qgf_core.critic_training import trainer
from qgf_core.critic_training.trainer import load_run_state, train_critic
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
    assert sorted(p.name for p in critic_dir.iterdir()) == ["README.md", "config.json", "curves.csv", "curves.png", "model.safetensors"]  # README.md: the model card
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

    from qgf_core.critic_training import iql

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

    base = ["train", "--data-dir", str(tmp_path), "--device", "cpu", "--preset", "paper", "--dim-model", "16", "--layers", "1", "--heads", "2"]
    result = CliRunner().invoke(app, [*base, str(store), "--epochs", "1", "--name", "cli", "--members", "2", "--no-quality"])
    assert result.exit_code == 0, result.output
    assert "epoch 1 kept" in " ".join(result.output.split())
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
    from qgf_core.policy.loading import load_policy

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


# --- convergence: neutral start, step budget, selection, Monte-Carlo target, finished flag ------------

MLP = CriticConfig(arch="mlp", dim_model=32, n_layers=2, token_proj_dim=4, zero_init_head=True)


def test_zero_init_head_starts_every_q_at_exactly_zero(store):
    from qgf_core.critic.modeling_critic import build_critic, build_value

    batch = ChunkDataset(store, TRAIN).__getitems__(list(range(6)))
    for config in (MLP, CriticConfig(dim_model=16, n_layers=1, n_heads=2, dim_feedforward=32, zero_init_head=True)):
        torch.manual_seed(3)
        q = build_critic(config, 8, (8, 16), 8, 50).eval()
        v = build_value(config, 8, (8, 16)).eval()
        assert torch.equal(q(batch["state"], batch["tokens"], batch["actions"]), torch.zeros(6))
        assert torch.equal(v(batch["state"], batch["tokens"]), torch.zeros(6))
    torch.manual_seed(3)
    offset = build_critic(TINY, 8, (8, 16), 8, 50).eval()(batch["state"], batch["tokens"], batch["actions"])
    assert offset.abs().min() > 0  # the random head: every input starts away from zero


def test_monte_carlo_returns_follow_each_chain_back_from_its_end():
    from qgf_core.chunks.dataset import monte_carlo_returns

    # two episodes: frames 0 -> 50 -> 100 (success at the end) and 200 -> 250 (failure)
    frame = np.array([0, 50, 100, 200, 250])
    next_frame = np.array([50, 100, 100, 250, 250])
    reward = np.array([0, 0, 1, 0, 0], dtype=np.float32)
    terminal = np.array([0, 0, 1, 0, 1])
    g = monte_carlo_returns(frame, next_frame, reward, terminal, 0.9)
    np.testing.assert_allclose(g, [0.81, 0.9, 1.0, 0.0, 0.0], rtol=1e-6)
    with pytest.raises(ValueError, match="not a later chunk"):
        monte_carlo_returns(frame[:2], next_frame[:2], reward[:2], terminal[:2], 0.9)


def test_step_budget_validates_every_n_steps_and_keeps_the_lowest_return_loss(store, tmp_path):
    iql = IQLConfig(steps=7, eval_every=3, batch_size=4, select_by="return", target="iql")
    result = train_critic(store, tmp_path / "critics" / "s", tmp_path / "runs" / "s", MLP, iql, device="cpu", show_progress=False)
    assert [row["step"] for row in result.curves] == [3, 6, 7]
    losses = [row["val_return_loss"] for row in result.curves]
    assert result.selected_epoch == 1 + int(np.argmin(losses)) and result.val_td_loss == pytest.approx(min(losses))
    config = json.loads((tmp_path / "critics" / "s" / "config.json").read_text())
    assert config["finished"] is True and config["selected_step"] == result.curves[result.selected_epoch - 1]["step"]


def test_select_by_last_keeps_the_end_of_the_budget_whatever_the_validation_loss(store, tmp_path, monkeypatch):
    fixed = iter([0.1, 0.5, 0.9])  # a validation curve that only gets worse: "return" would keep round 1
    monkeypatch.setattr(trainer, "validation_return_loss", lambda *a, **k: next(fixed))
    iql = IQLConfig(steps=6, eval_every=2, batch_size=4, select_by="last", target="mc")
    result = train_critic(store, tmp_path / "critics" / "last", tmp_path / "runs" / "last", MLP, iql, device="cpu", show_progress=False)
    assert result.selected_epoch == 3 and result.val_td_loss == 0.9
    monkeypatch.undo()
    whole = train_critic(store, tmp_path / "critics" / "all", tmp_path / "runs" / "all", MLP,
                         IQLConfig(steps=6, eval_every=6, batch_size=4, select_by="return", target="mc"), device="cpu", show_progress=False)
    deployed, final = _weights(result.critic_dir), _weights(whole.critic_dir)  # the same seed's weights after all 6 steps
    assert all(torch.equal(deployed[k], final[k]) for k in final)
    assert json.loads((result.critic_dir / "config.json").read_text())["selected_step"] == 6


def test_cosine_schedule_sets_each_steps_learning_rate_from_the_budget(store, tmp_path, monkeypatch):
    from qgf_core.critic_training import iql as iql_module

    seen, real_step = [], iql_module.mc_step

    def recording_step(member, batch, config, *rest):
        seen.append((member.q_opt.param_groups[0]["lr"], member.v_opt.param_groups[0]["lr"]))
        return real_step(member, batch, config, *rest)

    monkeypatch.setattr(iql_module, "mc_step", recording_step)
    iql = IQLConfig(steps=6, eval_every=3, batch_size=4, target="mc", select_by="last", lr=1e-3, lr_schedule="cosine")
    result = train_critic(store, tmp_path / "critics" / "cos", tmp_path / "runs" / "cos", MLP, iql, device="cpu", show_progress=False)
    assert [q for q, _ in seen] == [pytest.approx(iql_module.scheduled_lr(1e-3, s, 6, "cosine")) for s in range(6)]
    assert all(q == v for q, v in seen) and seen[0][0] == pytest.approx(1e-3) and seen[-1][0] < 1e-4
    assert json.loads((result.critic_dir / "config.json").read_text())["train"]["lr_schedule"] == "cosine"
    with pytest.raises(QGFError, match="schedule"):
        IQLConfig(lr_schedule="linear")


def test_monte_carlo_target_regresses_q_on_the_return_without_a_value_model(store, tmp_path):
    iql = IQLConfig(steps=4, eval_every=2, batch_size=4, target="mc", select_by="return", lr=1e-2)
    result = train_critic(store, tmp_path / "critics" / "mc", tmp_path / "runs" / "mc", MLP, iql, device="cpu", show_progress=False)
    assert all(np.isnan(row["train_v_loss"]) and np.isnan(row["val_td_loss"]) for row in result.curves)
    assert all(np.isfinite(row["val_return_loss"]) for row in result.curves)
    state = load_run_state(tmp_path / "runs" / "mc")
    assert not state["members"][0]["v_opt"]["state"]  # AdamW keeps no moments: the value model never stepped


def test_latest_skips_unfinished_critics_and_an_early_kill_is_resumable(store, tmp_path):
    from qgf_core.paths import newest_critic

    _train(store, tmp_path, name="done", epochs=1)
    # A run killed after its first checkpoint but before finishing: config.json says finished false.
    _train(store, tmp_path, name="killed", epochs=1)
    config_path = tmp_path / "critics" / "killed" / "config.json"
    config = json.loads(config_path.read_text())
    config["finished"] = False
    config_path.write_text(json.dumps(config))
    assert newest_critic(tmp_path).name == "done"
    # A run killed before its first checkpoint: a critic directory but no run state; --resume starts it over.
    (tmp_path / "critics" / "early").mkdir(parents=True)
    result = _train(store, tmp_path, name="early", epochs=1, resume=True)
    assert result.selected_epoch == 1 and newest_critic(tmp_path).name == "early"


def test_quality_figures_measure_what_they_name(store, tmp_path, monkeypatch):
    """critic_quality's figures against ones computed here from the store, for critics whose Q is known:
    the realized return (calibrated, ranked right), minus it (ranked backwards), and the episode's row."""
    from qgf_core.critic_training import quality

    _train(store, tmp_path, name="q", epochs=1)
    critic_dir = tmp_path / "critics" / "q"
    with h5py.File(store, "r") as f:
        rows = np.flatnonzero(f["chunks/split"][:] == VAL)
        episode_of_chunk = f["chunks/episode"][:]
        outcome_of_episode = np.asarray([o.decode() if isinstance(o, bytes) else o for o in f["episodes/outcome"][:]])
        terminal, reward = f["chunks/terminal"][:][rows].astype(bool), f["chunks/reward"][:][rows]
    episode = episode_of_chunk[rows]
    success = outcome_of_episode[episode] == "success"
    assert success.any() and (~success).any() and (terminal & (reward == 0)).any() and (reward > 0).any()

    def with_q(q_of_view):
        monkeypatch.setattr(quality, "_q_values", lambda critic, view, device: np.asarray(q_of_view(view), dtype=np.float32))
        return quality.critic_quality(critic_dir, store)

    figures = with_q(lambda view: view.returns)
    assert figures["val_chunks"] == len(rows) and figures["val_episodes"] == len(np.unique(episode))
    assert figures["auroc_all"] == 1.0 and figures["auroc"] == 1.0 and figures["auroc_chunks_counted"] > 0
    assert figures["q_return_mse"] == 0.0 and figures["q_mean"] == pytest.approx(figures["return_mean"])
    assert figures["q_terminal_failure"] == 0.0 and figures["q_reward"] == pytest.approx(1.0)
    assert with_q(lambda view: -view.returns)["auroc_all"] == 0.0

    figures = with_q(lambda view: episode_of_chunk[view.dataset.rows])
    assert figures["q_success"] == pytest.approx(episode[success].mean()) and figures["q_failure"] == pytest.approx(episode[~success].mean())

    quality.write_quality(critic_dir, figures)
    saved = json.loads((critic_dir / "config.json").read_text())["quality"]
    assert saved["val_chunks"] == len(rows) and saved["q_success"] == pytest.approx(figures["q_success"])
    assert (critic_dir / "quality.png").stat().st_size > 0


def test_auroc_matches_its_definition():
    from qgf_core.critic_training.quality import auroc, matched_phase_auroc

    scores = np.array([0.9, 0.8, 0.3, 0.1, 0.5, 0.5])
    positive = np.array([True, True, False, False, True, False])
    pairs = [(p, n) for p in scores[positive] for n in scores[~positive]]
    expected = np.mean([1.0 if p > n else 0.5 if p == n else 0.0 for p, n in pairs])
    assert auroc(scores, positive) == pytest.approx(expected)
    # within phases: phase 0 perfectly ranked, phase 1 inverted -> weighted 0.5
    value, counted = matched_phase_auroc(np.array([1.0, 0.0, 0.0, 1.0]), np.array([True, False, True, False]), np.array([0, 0, 1, 1]))
    assert value == pytest.approx(0.5) and counted == 4


def test_same_observation_ranking_counts_only_mixed_groups():
    from qgf_core.critic_training.quality import same_observation_ranking

    q = np.array([0.9, 0.2, 0.5, 0.7, 0.1, 0.3])
    success = np.array([True, False, False, True, True, True])
    keys = [b"a", b"a", b"a", b"b", b"b", b"c"]  # a: mixed (1 success, 2 failures); b: all success; c: alone
    out = same_observation_ranking(q, success, keys)
    assert out["same_obs_groups"] == 1 and out["same_obs_pairs"] == 2 and out["same_obs_rank_accuracy"] == 1.0
    assert out["same_obs_pick_success"] == 1.0 and out["same_obs_random_success"] == pytest.approx(1 / 3)


# --- the same-observation contrast loss ---------------------------------------------------------------

def test_contrast_loss_ignores_the_state_value_and_matches_hand_computation():
    from qgf_core.critic_training.iql import contrast_loss

    g_a, g_b = torch.tensor([1.0, 0.0, 0.5]), torch.tensor([0.0, 0.0, 1.0])
    offset = torch.tensor([3.0, -2.0, 0.7])  # any value of the state cancels in the difference
    assert contrast_loss(g_a + offset, g_b + offset, g_a, g_b).item() == 0.0
    q_a, q_b = torch.tensor([0.2, 0.1, 0.5]), torch.tensor([0.2, 0.0, 0.5])
    expected = np.mean([(0.0 - 1.0) ** 2, (0.1 - 0.0) ** 2, (0.0 + 0.5) ** 2])
    assert contrast_loss(q_a, q_b, g_a, g_b).item() == pytest.approx(expected)


@pytest.fixture(scope="module")
def repeated(tmp_path_factory):
    # Pairs of episodes share their first observation; outcomes alternate, so every pair is mixed.
    return make_chunk_store(tmp_path_factory.mktemp("rep") / "chunks.h5", episodes=8, token_shape=(8, 16), scene_repeats=2, val_every=4)


def test_same_observation_groups_are_the_repeated_first_chunks_and_pairs_differ_in_return(repeated):
    view = TransitionView(ChunkDataset(repeated, TRAIN), 0.99)
    groups = view.same_observation_groups()
    d = view.dataset
    first_rows = sorted(i for i in range(len(d)) if d.frame[i] % 120 == 0)
    assert len(first_rows) == 6  # scenes 0-2 train (two episodes each), scene 3 validation
    assert sorted(int(r) for g in groups for r in g) == first_rows and all(len(g) == 2 for g in groups)
    pairs = view.contrast_batch(np.random.default_rng(0), 16)
    assert torch.all(pairs["return_a"] != pairs["return_b"])
    states = {tuple(d.state[d.frame[i]].tolist()) for i in first_rows}  # each pair's one observation is a scene's first
    assert {tuple(s.tolist()) for s in pairs["state"]} <= states and len(states) == 3
    plain = TransitionView(ChunkDataset(make_chunk_store(repeated.parent / "plain.h5", episodes=6), TRAIN), 0.99)
    assert plain.same_observation_groups() == []


def test_contrast_training_is_deterministic_and_needs_repeated_scenes(repeated, store, tmp_path):
    iql = IQLConfig(steps=4, eval_every=2, batch_size=4, target="mc", select_by="return", contrast_weight=1.0, contrast_pairs=4)
    one = train_critic(repeated, tmp_path / "critics" / "a", tmp_path / "runs" / "a", MLP, iql, device="cpu", show_progress=False)
    two = train_critic(repeated, tmp_path / "critics" / "b", tmp_path / "runs" / "b", MLP, iql, device="cpu", show_progress=False)
    assert [r["train_q_loss"] for r in one.curves] == [r["train_q_loss"] for r in two.curves]
    plain = train_critic(repeated, tmp_path / "critics" / "p", tmp_path / "runs" / "p", MLP,
                         IQLConfig(steps=4, eval_every=2, batch_size=4, target="mc", select_by="return"), device="cpu", show_progress=False)
    assert [r["train_q_loss"] for r in one.curves] != [r["train_q_loss"] for r in plain.curves]  # the pairs enter the loss
    with pytest.raises(QGFError, match="has none in its training split; record critic data with `qgf record --scene-repeats K`"):
        train_critic(store, tmp_path / "critics" / "n", tmp_path / "runs" / "n", MLP, iql, device="cpu", show_progress=False)
    with pytest.raises(QGFError, match="--contrast-weight needs --target mc"):
        IQLConfig(target="iql", contrast_weight=1.0)
