"""`qgf record`: real simulator episodes of a real (tiny) SmolVLA into a LeRobotDataset lerobot reads back.

Episodes are short (3 s of simulated time = 45 frames) and chunks are replanned every 20 actions, so
each episode has chunks at frames 0, 20 and 40.
"""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

TIMEOUT_S = 3.0
REPLAN = 20
FRAMES = int(TIMEOUT_S * 15)


def qgf(*args: str):
    from qgf_cli.main import app

    return CliRunner().invoke(app, [str(a) for a in args], catch_exceptions=True)


def record_args(root: Path, policy_dir: Path, *extra: str) -> list[str]:
    return ["record", "--out", str(root), "--policy", str(policy_dir), "--timeout-s", f"{TIMEOUT_S:g}",
            "--replan-every", str(REPLAN), "--device", "cpu", *extra]


def frames_of(dataset, episode: int) -> list[dict]:
    start = int(dataset.meta.episodes[episode]["dataset_from_index"])
    stop = int(dataset.meta.episodes[episode]["dataset_to_index"])
    return [dataset[i] for i in range(start, stop)]


@pytest.fixture(scope="module")
def recording(tmp_path_factory, tiny_policy_dir):
    """Two baseline episodes, seed 7."""
    import torch

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("record") / "baseline-run"
    result = qgf(*record_args(root, tiny_policy_dir, "--episodes", "2", "--seed", "7"))
    assert result.exit_code == 0, result.output + repr(result.exception)
    return root


def test_recording_reads_back_with_lerobot(recording, tiny_policy):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset("local/baseline-run", root=recording, video_backend="pyav")
    assert dataset.num_episodes == 2
    for key in ("observation.images.body", "observation.images.wrist", "observation.state", "action",
                "chunk.actions", "chunk.produced", "chunk.q_unguided", "chunk.q_guided"):
        assert key in dataset.features, key
    assert tuple(dataset.features["chunk.actions"]["shape"]) == (50, 8)
    for episode in range(2):
        frames = frames_of(dataset, episode)
        assert len(frames) == FRAMES
        produced = [i for i, f in enumerate(frames) if float(f["chunk.produced"]) == 1.0]
        assert produced == list(range(0, FRAMES, REPLAN))
        actions = np.stack([f["action"].numpy() for f in frames])
        for start in produced:
            chunk = frames[start]["chunk.actions"].numpy()
            assert np.abs(chunk).sum() > 0
            executed = tiny_policy.unnormalize_actions(chunk[None])[0].numpy()
            n = min(REPLAN, FRAMES - start)
            np.testing.assert_allclose(executed[:n], actions[start:start + n], rtol=1e-5, atol=1e-5)
        others = [f for i, f in enumerate(frames) if i not in produced]
        assert all(float(np.abs(f["chunk.actions"].numpy()).sum()) == 0.0 for f in others)
        assert all(np.isnan(float(f["chunk.q_guided"])) for f in frames)  # unguided: no diagnostics
        assert frames[0]["observation.images.body"].shape == (3, 64, 64)


def test_session_and_labels_beside_the_dataset(recording, tiny_policy):
    from qgf_core.rollouts.labels import read_labels
    from qgf_core.rollouts.session import read_session

    session = read_session(recording)
    assert session.condition == "baseline" and session.critic is None and session.beta is None
    assert session.policy["fingerprint"] == tiny_policy.identity["fingerprint"]
    assert (session.seed, session.replan_every, session.timeout_s, session.source) == (7, REPLAN, TIMEOUT_S, "sim")
    assert [e.seed for e in session.episodes] == [7, 8]
    labels = read_labels(recording)
    for record in session.episodes:
        assert record.steps == FRAMES and record.first_motion_frame == 0
        assert record.duration_s == pytest.approx(TIMEOUT_S)
        assert labels[record.episode_index].outcome == record.sim_outcome
        assert labels[record.episode_index].source == "simulator"


def test_same_seed_gives_the_same_episode(recording, tiny_policy_dir, tmp_path):
    from qgf_core.rollouts.dataset import open_dataset

    again = tmp_path / "again"
    result = qgf(*record_args(again, tiny_policy_dir, "--episodes", "1", "--seed", "8"))
    assert result.exit_code == 0, result.output + repr(result.exception)
    first = np.stack([f["action"].numpy() for f in frames_of(open_dataset(recording), 1)])  # seed 7 + 1
    second = np.stack([f["action"].numpy() for f in frames_of(open_dataset(again), 0)])  # seed 8 + 0
    np.testing.assert_array_equal(first, second)


def test_resume_appends_and_keeps_the_first_episodes(recording, tiny_policy_dir, tmp_path):
    import shutil

    from qgf_core.rollouts.dataset import open_dataset
    from qgf_core.rollouts.session import read_session

    root = tmp_path / "baseline-run"
    shutil.copytree(recording, root)
    before = np.stack([f["action"].numpy() for f in frames_of(open_dataset(root), 0)])
    result = qgf(*record_args(root, tiny_policy_dir, "--episodes", "1", "--resume"))
    assert result.exit_code == 0, result.output + repr(result.exception)
    dataset = open_dataset(root)
    assert dataset.num_episodes == 3
    np.testing.assert_array_equal(np.stack([f["action"].numpy() for f in frames_of(dataset, 0)]), before)
    assert [e.seed for e in read_session(root).episodes] == [7, 8, 9]


def test_resume_refuses_other_settings_and_new_run_refuses_existing(recording, tiny_policy_dir):
    from qgf_core.errors import QGFError

    result = qgf(*record_args(recording, tiny_policy_dir, "--episodes", "1", "--resume", "--condition", "other"))
    assert isinstance(result.exception, QGFError) and "--condition" in str(result.exception)
    result = qgf(*record_args(recording, tiny_policy_dir, "--episodes", "1"))
    assert isinstance(result.exception, QGFError) and "--resume" in str(result.exception)
    result = qgf(*record_args(recording, tiny_policy_dir, "--episodes", "1", "--replan-every", "60"))
    assert isinstance(result.exception, QGFError) and "--replan-every" in str(result.exception)


class _CtrlCAfter:
    """The real policy source; Ctrl-C arrives while the chunk at `frame` of the episode `episode` is computed."""

    def __init__(self, source, episode: int, frame: int):
        self.source, self.episode, self.frame = source, episode, frame
        self.episodes_started = -1
        self.frame_in_episode = 0

    def start_episode(self, seed):
        self.episodes_started += 1
        self.frame_in_episode = 0
        self.source.start_episode(seed)

    def next_chunk(self, observation, task):
        if self.episodes_started == self.episode and self.frame_in_episode >= self.frame:
            raise KeyboardInterrupt
        self.frame_in_episode += REPLAN
        return self.source.next_chunk(observation, task)


def test_ctrl_c_mid_episode_keeps_finished_episodes(tmp_path, tiny_policy, monkeypatch):
    from qgf_core.rollouts import command
    from qgf_core.rollouts.dataset import open_dataset
    from qgf_core.rollouts.session import read_session
    from qgf_core.rollouts.sources import LocalPolicySource

    def interrupted_source(request, seed):
        source = _CtrlCAfter(LocalPolicySource(tiny_policy, seed=seed), episode=1, frame=REPLAN)
        return source, tiny_policy.identity, None, None, list(tiny_policy.camera_keys)

    monkeypatch.setattr(command, "_chunk_source", interrupted_source)
    root = tmp_path / "interrupted"
    request = command.RecordRequest(root=root, episodes=3, timeout_s=TIMEOUT_S, replan_every=REPLAN, seed=3, device="cpu")
    with pytest.raises(KeyboardInterrupt):
        command.record(request)
    assert [e.episode_index for e in read_session(root).episodes] == [0]
    assert open_dataset(root).num_episodes == 1
    assert not (root / "images").exists()  # the half episode's temporary frames are gone


@pytest.mark.slow
def test_killed_process_mid_episode_keeps_finished_episodes(tmp_path, tiny_policy_dir):
    """SIGKILL of a real `qgf record` process (no chance to clean up) during its second episode."""
    import subprocess
    import sys

    from qgf_core.rollouts.dataset import open_dataset
    from qgf_core.rollouts.session import read_session

    root = tmp_path / "killed"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    child = subprocess.Popen([sys.executable, "-m", "qgf_cli", *record_args(root, tiny_policy_dir, "--episodes", "5", "--seed", "3")],
                             env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        session_file = root / "qgf_session.json"
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and child.poll() is None:
            if session_file.exists() and json.loads(session_file.read_text())["episodes"]:
                break
            time.sleep(0.02)
        time.sleep(0.3)  # inside the second episode (45 frames take seconds)
        child.send_signal(signal.SIGKILL)
        child.wait(30)
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode == -signal.SIGKILL
    saved = read_session(root).episodes
    assert 1 <= len(saved) < 5
    dataset = open_dataset(root)
    assert dataset.num_episodes == len(saved)
    assert len(frames_of(dataset, 0)) == FRAMES

    result = qgf(*record_args(root, tiny_policy_dir, "--episodes", "1", "--resume"))
    assert result.exit_code == 0, result.output + repr(result.exception)
    assert open_dataset(root).num_episodes == len(saved) + 1
    assert [e.seed for e in read_session(root).episodes] == list(range(3, 3 + len(saved) + 1))


def _tiny_critic(directory: Path, policy) -> Path:
    import torch

    from qgf_core.critic.artifact import save_critic

    from qgf_core.critic.configuration_critic import CriticConfig

    from qgf_core.critic.modeling_critic import build_critic

    torch.manual_seed(0)
    critic = build_critic(CriticConfig(dim_model=16, n_layers=1, n_heads=2, dim_feedforward=32), 8, policy.token_shape, 8)
    return save_critic(directory, critic, state_dim=8, action_dim=8, chunk_size=50, token_shape=policy.token_shape,
                       token_form=policy.token_form, policy=policy.identity, chunk_file="none", chunk_file_sha="none",
                       selected_epoch=0, val_td_loss=float("nan"), train={})


def test_guided_recording_stores_diagnostics(tmp_path, tiny_policy_dir, tiny_policy):
    from qgf_core.rollouts.dataset import open_dataset
    from qgf_core.rollouts.layout import GUIDANCE_FILE
    from qgf_core.rollouts.session import read_session

    data = tmp_path / "data"
    _tiny_critic(data / "critics" / "c1", tiny_policy)
    result = qgf("record", "--data-dir", data, "--name", "guided", "--policy", tiny_policy_dir, "--critic", "latest",
                 "--beta", "2", "--timeout-s", "2", "--replan-every", str(REPLAN), "--device", "cpu", "--episodes", "1")
    assert result.exit_code == 0, result.output + repr(result.exception)
    root = data / "raw" / "guided"
    session = read_session(root)
    assert session.condition == "qgf-beta2" and session.beta == 2.0 and session.critic["name"] == "c1"
    frames = frames_of(open_dataset(root), 0)
    produced = [f for f in frames if float(f["chunk.produced"]) == 1.0]
    assert len(produced) == 2
    assert all(np.isfinite(float(f["chunk.q_guided"])) and np.isfinite(float(f["chunk.q_unguided"])) for f in produced)
    log = json.loads((root / GUIDANCE_FILE).read_text())
    assert [c["frame_index"] for c in log["episodes"]["0"]] == [0, REPLAN]

    # Unguided re-ranking gets its own default condition, so `qgf report` never pools it with QGF's episodes.
    result = qgf("record", "--data-dir", data, "--policy", tiny_policy_dir, "--critic", "latest", "--best-of-n", "2",
                 "--best-of-n-unguided", "--timeout-s", "1", "--replan-every", str(REPLAN), "--device", "cpu", "--episodes", "1")
    assert result.exit_code == 0, result.output + repr(result.exception)
    (rerank,) = [p for p in (data / "raw").iterdir() if p.name != "guided"]
    assert rerank.name.startswith("best-of-2-rerank-") and read_session(rerank).condition == "best-of-2-rerank"


def _robot_config(tmp_path: Path) -> Path:
    config = tmp_path / "robot.yaml"
    config.write_text(f"type: qgf_sim\nid: sim_arm\nimage_size: 64\nseed: 5\ncalibration_dir: {tmp_path / 'calib'}\n")
    return config


def test_sim_robot_path_asks_the_operator(tmp_path, tiny_policy_dir):
    """The lerobot-Robot path (config file, lerobot's factory, features, get_observation / send_action)
    with the simulator as the robot; the operator ends each episode and gives its outcome."""
    from qgf_core.rollouts.dataset import open_dataset
    from qgf_core.rollouts.labels import read_labels
    from qgf_core.rollouts.command import RecordRequest, record
    from qgf_core.rollouts.session import read_session

    asked = []

    def operator(question: str) -> str:
        asked.append(question)
        return {0: "s", 1: "failure"}[len([q for q in asked if "outcome" in q]) - 1] if "outcome" in question else ""

    root = tmp_path / "robot-run"
    figures = record(RecordRequest(
        root=root, episodes=2, policy=str(tiny_policy_dir), robot_config=_robot_config(tmp_path), timeout_s=30,
        replan_every=REPLAN, device="cpu", prompt=operator, operator_stop=lambda episode, clock_s: clock_s >= 0.5,
    ))
    assert figures.done == 2 and figures.successes == 1
    assert sum("outcome" in q for q in asked) == 2
    labels = read_labels(root)
    assert [(labels[i].outcome, labels[i].source) for i in (0, 1)] == [("success", "operator"), ("failure", "operator")]
    session = read_session(root)
    assert session.source == "robot" and session.extra["robot_type"] == "qgf_sim"
    assert all(e.sim_outcome is None and e.seed is None for e in session.episodes)
    # The operator ended each episode at 0.5 s on the wall clock; the loop never runs faster than 15 Hz.
    assert all(e.duration_s >= 0.5 and 1 <= e.steps <= 0.5 * 15 + 2 for e in session.episodes), session.episodes
    dataset = open_dataset(root)
    assert dataset.num_episodes == 2
    assert dataset.features["observation.state"]["names"][0] == "joint1.pos"
    assert dataset.features["observation.images.body"]["dtype"] == "video"  # videos by default on a robot


def test_robot_timeout_is_decided_by_the_clock(tmp_path, tiny_policy_dir):
    from qgf_core.rollouts.labels import read_labels
    from qgf_core.rollouts.session import read_session

    root = tmp_path / "robot-timeout"
    result = qgf("record", "--out", root, "--policy", tiny_policy_dir, "--robot-config", _robot_config(tmp_path),
                 "--timeout-s", "0.6", "--device", "cpu", "--episodes", "1", "--no-video", "--outcome-from", "success")
    assert result.exit_code == 0, result.output + repr(result.exception)
    assert (read_labels(root)[0].outcome, read_labels(root)[0].source) == ("timeout", "clock")
    assert read_session(root).episodes[0].sim_outcome == "timeout"


def test_bad_robot_config_is_one_sentence(tmp_path, tiny_policy_dir):
    from qgf_core.errors import QGFError

    config = tmp_path / "robot.yaml"
    config.write_text("type: no_such_robot\n")
    result = qgf("record", "--out", tmp_path / "x", "--policy", tiny_policy_dir, "--robot-config", config, "--episodes", "1")
    assert isinstance(result.exception, QGFError) and "robot.yaml" in str(result.exception)


def test_served_episode_equals_the_in_process_one(recording, tiny_policy, tmp_path):
    """`qgf record --server`: the episode goes through `qgf serve` (lerobot's gRPC protocol) and, with the
    same episode seed, is the in-process episode action for action."""
    from qgf_core.rollouts.dataset import open_dataset
    from qgf_core.rollouts.session import read_session
    from qgf_core.serve import ServeConfig
    from qgf_core.serve.server import start_server

    running = start_server(ServeConfig(port=0, critic=None, log_path=tmp_path / "serve.jsonl", log_every=0, device="cpu"),
                           say=lambda line: None, frozen=tiny_policy)
    try:
        root = tmp_path / "served"
        result = qgf("record", "--out", root, "--server", running.address, "--timeout-s", f"{TIMEOUT_S:g}",
                     "--replan-every", str(REPLAN), "--episodes", "1", "--seed", "8")
        assert result.exit_code == 0, result.output + repr(result.exception)
    finally:
        running.stop()
    session = read_session(root)
    assert session.condition == "baseline" and session.extra["server"] == running.address
    assert session.policy["fingerprint"] == tiny_policy.identity["fingerprint"]
    served = np.stack([f["action"].numpy() for f in frames_of(open_dataset(root), 0)])
    local = np.stack([f["action"].numpy() for f in frames_of(open_dataset(recording), 1)])  # seed 7 + 1
    np.testing.assert_allclose(served, local, rtol=0, atol=1e-5)


def test_parallel_workers_record_the_same_episodes_as_one_process(recording, tiny_policy_dir, tmp_path):
    """--workers 2 runs episodes in spawned processes but seeds and writes them exactly like the serial
    loop: the same frames, chunks and outcomes, in episode order (the fixture recorded seed 7 serially)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path / "parallel-run"
    result = qgf(*record_args(root, tiny_policy_dir, "--episodes", "2", "--seed", "7", "--workers", "2"))
    assert result.exit_code == 0, result.output + repr(result.exception)
    serial = LeRobotDataset("local/baseline-run", root=recording, video_backend="pyav")
    parallel = LeRobotDataset("local/parallel-run", root=root, video_backend="pyav")
    assert parallel.num_episodes == serial.num_episodes == 2
    for episode in range(2):
        a, b = frames_of(serial, episode), frames_of(parallel, episode)
        assert len(a) == len(b)
        for fa, fb in zip(a, b):
            for key in ("observation.state", "action", "chunk.actions", "observation.images.wrist"):
                assert np.array_equal(fa[key].numpy(), fb[key].numpy()), (episode, key)
    sessions = [json.loads((r / "qgf_session.json").read_text()) for r in (recording, root)]
    outcomes = [[(e["seed"], e["sim_outcome"], e["steps"]) for e in s["episodes"]] for s in sessions]
    assert outcomes[0] == outcomes[1]


def test_scene_repeats_share_the_scene_but_not_the_noise(tiny_policy_dir, tmp_path):
    """--scene-repeats 2: episodes 0 and 1 start from the same scene (same first observation) and draw
    different sampler noise (different first chunk); episode 2 is the next scene."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path / "repeats"
    result = qgf(*record_args(root, tiny_policy_dir, "--episodes", "3", "--seed", "5", "--scene-repeats", "2", "--timeout-s", "1"))
    assert result.exit_code == 0, result.output + repr(result.exception)
    dataset = LeRobotDataset("local/repeats", root=root, video_backend="pyav")
    first = [frames_of(dataset, e)[0] for e in range(3)]
    assert np.array_equal(first[0]["observation.images.body"].numpy(), first[1]["observation.images.body"].numpy())
    assert not np.array_equal(first[0]["chunk.actions"].numpy(), first[1]["chunk.actions"].numpy())
    assert not np.array_equal(first[0]["observation.images.body"].numpy(), first[2]["observation.images.body"].numpy())
    session = json.loads((root / "qgf_session.json").read_text())
    assert [e["seed"] for e in session["episodes"]] == [5, 5, 6]
    assert session["extra"]["scene_repeats"] == 2


def test_parallel_recording_keeps_at_most_two_episodes_per_worker_in_flight(monkeypatch):
    """The serial writer is the bottleneck: workers must not run ahead and pile finished episodes up in memory."""
    import multiprocessing

    from qgf_core.rollouts import parallel, recorder

    state = {"submitted": 0, "written": 0, "ahead": 0}

    class Done:
        def __init__(self, value):
            self.value = value

        def get(self):
            return self.value

    class FakePool:  # runs each job at submission, counting how far submission gets ahead of writing
        def __init__(self, processes, initializer=None, initargs=()):
            self.processes = processes

        def apply_async(self, fn, args):
            group, config = args  # one episode per group without --batch
            (index, scene, noise), = group
            state["submitted"] += 1
            state["ahead"] = max(state["ahead"], state["submitted"] - state["written"])
            return Done([(index, [{"frame": index}], f"result {index}")])

        def close(self):
            pass

        def terminate(self):
            pass

        def join(self):
            pass

    class FakeContext:
        Pool = FakePool

    class Writer:
        num_episodes = 0

        def add_frame(self, frame):
            assert frame == {"frame": self.num_episodes}

    writer = Writer()

    def finished(result, scene):
        assert result == f"result {writer.num_episodes}"
        writer.num_episodes += 1
        state["written"] += 1

    monkeypatch.setattr(multiprocessing, "get_context", lambda method: FakeContext())
    config = recorder.RecordConfig(episodes=20, workers=3)
    parallel.record_parallel(writer, config, factory=None, finished=finished)
    assert state["written"] == state["submitted"] == 20 and writer.num_episodes == 20
    assert state["ahead"] == 2 * 3 + 1  # two per worker in flight, plus the one being written
