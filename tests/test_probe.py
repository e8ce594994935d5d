"""`qgf probe`: restored simulator states are exact, rollouts are deterministic per noise seed, the JSON has
its fields, an interrupted probe resumes, and a robot session gets one sentence.

Real MuJoCo, the shipped base policy, short episodes (3 s of simulated time, chunks replanned every
20 actions) so every state and rollout is cheap.
"""

from __future__ import annotations

import json
import math
import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import spearmanr

from qgf_core.errors import QGFError
from qgf_core.probe.configuration_probe import ProbeConfig

REPO = Path(__file__).resolve().parents[1]
TIMEOUT_S, REPLAN = 3.0, 20


def _config(**kw) -> ProbeConfig:
    base = dict(states=2, chunks=3, rollouts=2, seed=300000, timeout_s=TIMEOUT_S, replan_every=REPLAN, device="cpu")
    return ProbeConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def prober():
    import torch

    torch.set_num_threads(1)
    from qgf_core.probe.probe import Prober, plan_states

    config = _config()
    setup, _ = plan_states(config)
    p = Prober(config, setup)
    yield p
    p.close()


@pytest.fixture(scope="module")
def tiny_probe(prober, tmp_path_factory):
    from qgf_core.probe.probe import run_probe

    out = tmp_path_factory.mktemp("probe") / "probe.json"
    ticks = []
    payload = run_probe(_config(), out, on_progress=lambda f: ticks.append(dict(f)), prober=prober)
    return out, payload, ticks


def test_restored_state_gives_the_same_observation_and_rollout(prober):
    from qgf_core.probe.probe import plan_states
    from qgf_core.sim.configuration_sim import SimConfig
    from qgf_core.sim.env import BottleToBoxEnv

    _, specs = plan_states(_config())
    state = prober.fresh_state(specs[0])
    actions, _, _ = prober.candidates(state["observation"], 2, seed=1)
    first = prober.rollout(state["snapshot"], actions[0], noise_seed=11)
    second = prober.rollout(state["snapshot"], actions[0], noise_seed=11)  # the env was moved on in between
    assert (first.outcome, first.steps) == (second.outcome, second.steps)
    assert np.array_equal(first.qpos, second.qpos)  # bit for bit
    other_chunk = prober.rollout(state["snapshot"], actions[1], noise_seed=11)
    assert not np.array_equal(first.qpos, other_chunk.qpos)  # the chunk matters, so the check above could fail
    assert prober.restores_exactly(state)

    # The snapshot pickles (workers) and restores into another env instance, observation and future alike.
    snapshot = pickle.loads(pickle.dumps(state["snapshot"]))
    env = BottleToBoxEnv(SimConfig(timeout_s=TIMEOUT_S))
    env.reset(seed=1)  # another scene first
    env.set_state(snapshot)
    obs = env.observe()
    assert np.array_equal(obs["agent_pos"], state["observation"]["observation.state"])
    for cam in ("body", "wrist"):
        assert np.array_equal(obs["pixels"][cam], state["observation"][f"observation.images.{cam}"])
    prober.env.set_state(state["snapshot"])
    for a in actions[0][:10]:
        env.step(a)
        prober.env.step(a)
    assert np.array_equal(env.data.qpos, prober.env.data.qpos) and env.steps == prober.env.steps == state["frame"] + 10
    env.close()


def test_fresh_state_is_the_recorded_episode(prober):
    """A fresh episode is `qgf record --seed` episode j: its chunk boundaries are where the recorder replans."""
    from qgf_core.probe.probe import plan_states

    _, specs = plan_states(_config())
    state = prober.fresh_state(specs[1])
    assert state["frame"] % REPLAN == 0 and state["frame"] < state["episode_steps"]
    assert state["episode_outcome"] == "timeout" and state["episode_steps"] == int(TIMEOUT_S * 15)
    assert prober.fresh_state(specs[1])["frame"] == state["frame"]  # seeded choice


def test_json_has_the_fields(tiny_probe):
    out, payload, ticks = tiny_probe
    on_disk = json.loads(out.read_text())
    assert on_disk == json.loads(json.dumps(payload)) and on_disk["complete"] is True
    assert on_disk["format"] == "qgf-probe" and on_disk["critic"] is None
    assert on_disk["policy"]["name"] == "qgf-base-policy" and len(on_disk["policy"]["fingerprint"]) == 16
    assert [s["index"] for s in on_disk["states"]] == [0, 1]
    for s in on_disk["states"]:
        assert len(s["p"]) == 3 and len(s["outcomes"]) == 3 and all(len(r) == 2 for r in s["outcomes"])
        assert s["restore_exact"] is True and s["episode_seed"] == 300000 + s["index"]
        p = [sum(o == "success" for o in row) / 2 for row in s["outcomes"]]
        assert s["p"] == p and s["oracle"] == max(p) and s["mean_p"] == pytest.approx(np.mean(p))
        assert all(o in ("success", "failure", "timeout") for row in s["outcomes"] for o in row)
        # every rollout runs to the recorded clock at most: 3 s = 45 frames from the episode's start
        assert all(s["frame"] + n <= 45 for row in s["rollout_steps"] for n in row)
    summary = on_disk["summary"]
    for key in ("states", "rollouts", "mean_p", "oracle", "oracle_heldout", "headroom", "p_spread", "states_with_spread",
                "timeouts", "restore_exact", "wall_per_rollout_s", "rollouts_per_s"):
        assert key in summary, key
    assert summary["states"] == 2 and summary["rollouts"] == 12 and summary["wall_per_rollout_s"] > 0
    assert "spearman" not in summary  # headroom only without a critic
    assert ticks[-1]["states_done"] == 2 and ticks[-1]["rollouts_done"] == 12


def test_interrupted_probe_resumes_and_other_settings_are_refused(tiny_probe, prober, tmp_path):
    from qgf_core.probe.probe import run_probe

    out, payload, _ = tiny_probe
    partial = json.loads(out.read_text())
    partial["states"] = partial["states"][:1]  # as if killed after the first state
    partial["complete"] = False
    resumed_file = tmp_path / "resumed.json"
    resumed_file.write_text(json.dumps(partial))
    ticks = []
    again = run_probe(_config(), resumed_file, on_progress=lambda f: ticks.append(dict(f)), prober=prober)
    assert ticks[-1]["resumed"] == 1 and ticks[-1]["rollouts_done"] == 12
    assert sum(1 for t in ticks if t["rollouts_done"] > 6) == 6 + 1  # only state 1 was rolled out again
    strip = lambda s: {k: v for k, v in s.items() if "wall" not in k}  # noqa: E731
    assert [strip(s) for s in again["states"]] == [strip(s) for s in payload["states"]]  # same numbers: deterministic
    with pytest.raises(QGFError, match="other settings"):
        run_probe(_config(chunks=4), resumed_file, prober=prober)


def test_critic_statistics_match_scipy():
    from qgf_core.probe.probe import state_statistics

    outcomes = [["success"] * 4, ["success", "failure", "failure", "failure"], ["failure"] * 3 + ["timeout"], ["success"] * 3 + ["failure"]]
    q = [0.1, 0.3, 0.2, 0.9]
    s = state_statistics(outcomes, q)
    assert s["p"] == [1.0, 0.25, 0.0, 0.75] and s["oracle"] == 1.0 and s["timeouts"] == 1
    assert s["critic_choice"] == 3 and s["critic_p"] == 0.75 and s["regret"] == 0.25
    assert s["spearman"] == pytest.approx(spearmanr(q, s["p"]).statistic)
    # held-out oracle: chunk chosen on rollouts 0-1 (chunk 0 and 3 tie at 1.0: the first), scored on rollouts 2-3
    assert s["oracle_heldout"] == 1.0 and s["mean_p_heldout"] == pytest.approx((1 + 0 + 0 + 0.5) / 4)
    flat = state_statistics([["failure"] * 2] * 3, [0.3, 0.1, 0.2])
    assert flat["spearman"] is None and flat["regret"] == 0.0 and not flat["has_spread"]


def _probe_with_critic(prober, tmp_path):
    """A one-state probe scored by a tiny random critic: (critic dir, probe JSON, payload)."""
    import torch

    from qgf_core.critic.artifact import load_critic, save_critic

    from qgf_core.critic.configuration_critic import CriticConfig

    from qgf_core.critic.modeling_critic import build_critic
    from qgf_core.probe.probe import Prober, run_probe

    policy = prober.policy
    torch.manual_seed(0)
    critic = build_critic(CriticConfig(dim_model=16, n_layers=1, n_heads=2, dim_feedforward=32), 8, policy.token_shape, 8)
    critic_dir = save_critic(tmp_path / "critics" / "c1", critic, state_dim=8, action_dim=8, chunk_size=50,
                             token_shape=policy.token_shape, token_form=policy.token_form, policy=policy.identity,
                             chunk_file="none", chunk_file_sha="none", selected_epoch=0, val_td_loss=float("nan"), train={})
    config = _config(states=1, critic=critic_dir)
    with_critic = Prober(config, prober.setup, policy=policy, critic=load_critic(critic_dir, policy=policy.identity))
    payload = run_probe(config, tmp_path / "p.json", prober=with_critic)
    return critic_dir, tmp_path / "p.json", payload


def test_probe_with_a_critic_scores_every_chunk(prober, tmp_path):
    _, _, payload = _probe_with_critic(prober, tmp_path)
    (s,) = payload["states"]
    assert len(s["q"]) == 3 and all(math.isfinite(q) for q in s["q"]) and len(set(s["q"])) == 3
    assert s["critic_choice"] == int(np.argmax(s["q"])) and s["regret"] == max(s["p"]) - s["p"][s["critic_choice"]]
    assert payload["critic"]["name"] == "c1" and "spearman" in payload["summary"] and "regret" in payload["summary"]


def test_rescoring_reuses_the_outcomes_and_reproduces_the_same_critic(prober, tmp_path):
    import torch

    from qgf_core.critic.artifact import save_critic

    from qgf_core.critic.configuration_critic import CriticConfig

    from qgf_core.critic.modeling_critic import build_critic
    from qgf_core.probe.probe import rescore_probe

    critic_dir, truth, payload = _probe_with_critic(prober, tmp_path)
    (s,) = payload["states"]
    again = rescore_probe(truth, critic_dir, tmp_path / "again.json")
    (t,) = again["states"]
    assert t["q"] == s["q"] and t["chunk_digest"] == s["chunk_digest"] and t["outcomes"] == s["outcomes"]
    assert {k: t[k] for k in ("critic_choice", "regret", "spearman")} == {k: s[k] for k in ("critic_choice", "regret", "spearman")}

    torch.manual_seed(1)  # another critic: same outcomes, its own scores
    other = build_critic(CriticConfig(dim_model=16, n_layers=1, n_heads=2, dim_feedforward=32), 8, prober.policy.token_shape, 8)
    other_dir = save_critic(tmp_path / "critics" / "c2", other, state_dim=8, action_dim=8, chunk_size=50,
                            token_shape=prober.policy.token_shape, token_form=prober.policy.token_form, policy=prober.policy.identity,
                            chunk_file="none", chunk_file_sha="none", selected_epoch=0, val_td_loss=float("nan"), train={})
    rescored = rescore_probe(truth, other_dir, tmp_path / "c2.json")
    (u,) = rescored["states"]
    assert u["outcomes"] == s["outcomes"] and u["p"] == s["p"] and u["q"] != s["q"]
    assert rescored["critic"]["name"] == "c2" and rescored["rescored_from"] == str(truth)
    assert json.loads((tmp_path / "c2.json").read_text())["states"][0]["q"] == u["q"]

    tampered = json.loads(truth.read_text())
    tampered["states"][0]["chunk_digest"] = "0" * 16  # chunks this machine does not draw
    (tmp_path / "tampered.json").write_text(json.dumps(tampered))
    with pytest.raises(QGFError, match="differ from the ones .* rolled out"):
        rescore_probe(tmp_path / "tampered.json", other_dir, tmp_path / "never.json")
    assert not (tmp_path / "never.json").exists()


def test_probe_of_a_recorded_session_replays_it_exactly(prober, tmp_path):
    """States of a session written by the recorder's own loop: the replayed joint state equals the recorded one bit for bit."""
    from qgf_core.probe.format import table_renderables
    from qgf_core.probe.probe import Prober, plan_states, run_probe
    from qgf_core.rollouts.dataset import RolloutWriter, rollout_features
    from qgf_core.rollouts.recorder import RecordConfig, SimEmbodiment, record_session
    from qgf_core.sim.configuration_sim import ACTION_NAMES as SIM_ACTION_NAMES
    from qgf_core.sim.configuration_sim import CAMERAS as SIM_CAMERAS
    from qgf_core.sim.configuration_sim import STATE_NAMES as SIM_STATE_NAMES
    from qgf_core.rollouts.session import Session, write_session
    from qgf_core.rollouts.sources import LocalPolicySource
    from qgf_core.sim.configuration_sim import SimConfig
    from qgf_core.sim.env import BottleToBoxEnv

    root = tmp_path / "raw" / "heldout"
    features = rollout_features({cam: (64, 64) for cam in SIM_CAMERAS}, list(SIM_STATE_NAMES), list(SIM_ACTION_NAMES))
    writer = RolloutWriter(root, features, robot_type="qgf_sim")
    session = Session(condition="baseline", policy=prober.policy.identity, seed=5, replan_every=REPLAN, timeout_s=TIMEOUT_S)
    write_session(root, session)
    embodiment = SimEmbodiment(BottleToBoxEnv(SimConfig(timeout_s=TIMEOUT_S)))
    record_session(embodiment, LocalPolicySource(prober.policy, seed=5), writer, session,
                   RecordConfig(episodes=1, seed=5, replan_every=REPLAN, timeout_s=TIMEOUT_S))
    embodiment.close()

    config = _config(session=root, chunks=2, rollouts=1, timeout_s=None)
    setup, specs = plan_states(config)
    assert setup.timeout_s == TIMEOUT_S and setup.source["kind"] == "session"  # the recorded clock
    payload = run_probe(config, tmp_path / "probe.json", prober=Prober(config, setup, policy=prober.policy))
    frames = [s["frame"] for s in payload["states"]]
    assert len(set(frames)) == 2 and all(f % REPLAN == 0 for f in frames)  # two boundaries of the one episode
    assert all(s["replay_exact"] is True and s["restore_exact"] is True for s in payload["states"])
    assert payload["summary"]["replay_exact"] is True and payload["states"][0]["episode_seed"] == 5

    from rich.console import Console

    console = Console(record=True, width=160)
    for renderable in table_renderables(payload):
        console.print(renderable)
    text = console.export_text()
    assert "Probe: 2 chunks x 1 rollouts" in text and "seed 5 (#0)" in text and "bit-for-bit: yes" in text


def test_robot_session_is_one_sentence(tmp_path):
    from qgf_core.rollouts.session import Session, write_session

    root = tmp_path / "raw" / "on-robot"
    root.mkdir(parents=True)
    write_session(root, Session(condition="baseline", policy={"name": "p", "fingerprint": "0" * 16}, source="robot"))
    with pytest.raises(QGFError, match="only on simulator sessions"):
        from qgf_core.probe.probe import plan_states

        plan_states(_config(session=root))
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    bad = subprocess.run([sys.executable, "-m", "qgf_cli.main", "probe", "on-robot", "--data-dir", str(tmp_path)],
                         capture_output=True, text=True, cwd=REPO, env=env, timeout=120)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr and "only on simulator sessions" in bad.stderr
    assert len([line for line in bad.stderr.strip().splitlines() if line.strip()]) <= 3  # one sentence (wrapped)


def test_bad_options_are_one_sentence():
    for kw, match in ((dict(chunks=1), "--chunks"), (dict(at="middle"), "--at"), (dict(replan_every=0), "--replan-every")):
        with pytest.raises(QGFError, match=match):
            _config(**kw)


@pytest.mark.slow
def test_two_worker_processes_give_the_same_numbers(tiny_probe, tmp_path):
    """`--workers 2` (spawned processes, each with its own policy and simulator) reproduces the in-process probe."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    out = tmp_path / "pool.json"
    run = subprocess.run([sys.executable, "-m", "qgf_cli.main", "probe", "--data-dir", str(tmp_path), "--states", "2", "--chunks", "3",
                          "--rollouts", "2", "--timeout-s", f"{TIMEOUT_S:g}", "--replan-every", str(REPLAN), "--workers", "2",
                          "--device", "cpu", "--out", str(out)], capture_output=True, text=True, cwd=REPO, env=env, timeout=900)
    assert run.returncode == 0, run.stderr
    strip = lambda s: {k: v for k, v in s.items() if "wall" not in k}  # noqa: E731
    assert [strip(s) for s in json.loads(out.read_text())["states"]] == [strip(s) for s in tiny_probe[1]["states"]]


def test_a_file_that_is_not_a_finished_probe_is_one_sentence(tmp_path):
    from qgf_core.probe.probe import read_probe_result

    for name, text in (("list.json", "[1]"), ("other.json", '{"format": "qgf-session"}'), ("broken.json", "{")):
        (tmp_path / name).write_text(text)
        with pytest.raises(QGFError, match=r"(is not a probe result with finished states|Cannot read the probe result)"):
            read_probe_result(tmp_path / name)
    with pytest.raises(QGFError, match=r"Cannot read the probe result .*missing\.json \(FileNotFoundError\)"):
        read_probe_result(tmp_path / "missing.json")
