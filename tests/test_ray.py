"""`qgf record --ray` and `qgf probe --ray` on a local Ray instance this module starts (the machine's 2 CPUs).

The same seeds as the serial path (the tiny SmolVLA, 3 s episodes replanned every 20 actions, decision
frames only): the same episodes in seed order, `--resume` goes on with the next seed, and an actor
killed with SIGKILL mid-run neither loses nor duplicates a finished episode (Ray restarts it and the
driver re-runs what it had not returned; only the driver writes).
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from test_campaign import REPLAN, SEED, TIMEOUT_S, columns, episodes, qgf, read

EPISODES = 4


def record(root: Path, policy_dir: Path, *extra, episodes: int = EPISODES) -> Path:
    result = qgf("record", "--out", root, "--policy", policy_dir, "--timeout-s", f"{TIMEOUT_S:g}", "--replan-every", REPLAN,
                 "--device", "cpu", "--episodes", episodes, "--frames", "decisions", *extra)
    assert result.exit_code == 0, result.output + repr(result.exception)
    return root


@pytest.fixture(scope="module")
def ray_instance():
    ray = pytest.importorskip("ray")  # installed by the test extra (qgf[ray]); CI has it
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="warning")
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def serial(tmp_path_factory, tiny_policy_dir):
    import torch

    torch.set_num_threads(1)
    return record(tmp_path_factory.mktemp("ray") / "serial", tiny_policy_dir, "--seed", SEED)


def same_episodes(root: Path, serial_root: Path) -> None:
    """The serial episodes, each once and in seed order, with its chunks (the first of each episode within
    1e-4: batched lanes round differently; later ones may follow the physics by as much)."""
    assert episodes(root) == episodes(serial_root)
    assert [e[0] for e in episodes(root)] == list(range(SEED, SEED + EPISODES))
    ours, theirs = columns(read(root)), columns(read(serial_root))
    assert np.array_equal(ours["episode_index"], theirs["episode_index"])
    assert np.array_equal(ours["control_step"], theirs["control_step"])
    first = np.flatnonzero(theirs["control_step"] == 0)
    assert len(first) == EPISODES
    assert np.abs(ours["chunk.actions"][first] - theirs["chunk.actions"][first]).max() < 1e-4
    assert np.array_equal(ours["wrist"][first], theirs["wrist"][first])  # the same scenes


def test_ray_records_the_serial_episodes_and_resume_continues_with_the_next_seed(ray_instance, serial, tiny_policy_dir, tmp_path):
    """--ray --batch 2 (one unit of two episodes in lockstep: one actor), then --resume --ray --workers 2
    (two actors, one episode each): the serial session's episodes, seed after seed."""
    root = record(tmp_path / "ray", tiny_policy_dir, "--seed", SEED, "--ray", "--batch", 2, episodes=2)
    assert [e[0] for e in episodes(root)] == [SEED, SEED + 1]
    assert not ray_instance.util.list_named_actors()  # the run's actors are gone
    record(root, tiny_policy_dir, "--resume", "--ray", "--workers", 2, episodes=EPISODES - 2)
    same_episodes(root, serial)


def test_a_killed_ray_worker_loses_and_duplicates_no_episode(ray_instance, serial, tiny_policy_dir, tmp_path):
    """SIGKILL an actor's process once the first episode is written: every episode is in the dataset once,
    as the serial path recorded it."""
    root = tmp_path / "killed"
    killed: dict = {}

    def kill_one_actor() -> None:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:
            try:
                written = len(json.loads((root / "qgf_session.json").read_text())["episodes"])
            except (OSError, ValueError, KeyError):
                written = 0
            if written >= 1 and "qgf-record-0" in ray_instance.util.list_named_actors():
                actor = ray_instance.get_actor("qgf-record-0")
                pid = ray_instance.get(actor.pid.options(concurrency_group="info").remote(), timeout=60)
                os.kill(pid, signal.SIGKILL)
                killed.update(pid=pid, written=written)
                return
            time.sleep(0.1)

    killer = threading.Thread(target=kill_one_actor, daemon=True)
    killer.start()
    record(root, tiny_policy_dir, "--seed", SEED, "--ray", "--workers", 2)
    killer.join(timeout=60)
    assert killed and killed["written"] < EPISODES, killed  # killed while episodes were still to come
    same_episodes(root, serial)


def test_probe_through_ray_gives_the_in_process_numbers(ray_instance, tiny_policy_dir, tmp_path):
    """`qgf probe --ray`: whole states on two actors, the same outcomes, Q-free statistics and chunks as one process."""
    from qgf_core.probe.configuration_probe import ProbeConfig
    from qgf_core.probe.probe import run_probe

    config = ProbeConfig(states=2, chunks=2, rollouts=1, seed=300000, timeout_s=TIMEOUT_S, replan_every=REPLAN, device="cpu",
                         policy=str(tiny_policy_dir))
    here = run_probe(config, tmp_path / "here.json")
    out = tmp_path / "ray.json"
    result = qgf("probe", "--data-dir", tmp_path, "--states", 2, "--chunks", 2, "--rollouts", 1, "--timeout-s", f"{TIMEOUT_S:g}",
                 "--replan-every", REPLAN, "--policy", tiny_policy_dir, "--device", "cpu", "--out", out, "--ray")
    assert result.exit_code == 0, result.output + repr(result.exception)
    strip = lambda s: {k: v for k, v in s.items() if "wall" not in k}  # noqa: E731
    assert [strip(s) for s in json.loads(out.read_text())["states"]] == [strip(s) for s in here["states"]]
    assert json.loads(out.read_text())["complete"]


def test_ray_not_installed_is_one_sentence(tiny_policy_dir, tmp_path, monkeypatch):
    from qgf_core.errors import QGFError

    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    result = qgf("record", "--out", tmp_path / "none", "--policy", tiny_policy_dir, "--episodes", 1, "--ray")
    assert isinstance(result.exception, QGFError) and "pip install qgf[ray]" in str(result.exception), repr(result.exception)
