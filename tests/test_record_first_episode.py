"""A recording killed before its first episode is saved leaves nothing under its name (issue 29 item 6).

Before, 13 of 29 kills of `qgf record` left a directory that LeRobotDataset could not read (meta/info.json
with no episode, a footer-less frames parquet, metadata without a label ...), and `--repair` did not make
it readable. Now a new recording is staged in a hidden sibling (`.<name>.first-episode`) until its first
episode is saved, labelled and listed, then renamed into place in one step. Here a real `qgf record`
(simulator, tiny SmolVLA) is SIGKILLed at points inside its first episode; afterwards the dataset is either
absent or read by LeRobotDataset, and `qgf record --resume` records into it, after which LeRobotDataset
reads every episode. The default suite kills at one point; `-m slow` at every one.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1", "COLUMNS": "200", "PYTHONPATH": str(REPO)}

# What to wait for, anywhere under the dataset or its staging directory, before SIGKILL.
POINTS = {
    "frames": "images/*/*/*.png",  # camera frames of the running episode
    "data": "data/*/*.parquet",  # the frames parquet being written (footer last)
    "metadata": "meta/episodes/*/*.parquet",  # the episode's metadata row
    "labels": "qgf_labels.json",  # labelled, not yet listed in the session
}
FAST = ("data",)  # one kill point in the default suite (two qgf record processes); the rest under -m slow


def _record(root: Path, policy: Path, *, resume: bool, episodes: int = 1) -> list[str]:
    args = [sys.executable, "-m", "qgf_cli.main", "record", "--out", str(root), "--policy", str(policy), "--timeout-s", "1",
            "--image-size", "32", "--device", "cpu", "--episodes", str(episodes), "--seed", "3"]
    return args + (["--resume"] if resume else [])


def _kill_at(cmd: list[str], root: Path, pattern: str, limit_s: float = 600) -> bool:
    """Run `cmd` and SIGKILL it as soon as `pattern` matches under `root` or its staging sibling; False if it ended first."""
    staging = root.parent / f".{root.name}.first-episode"  # recovery.staging_dir, spelled out so the test runs before it existed
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV, cwd=root.parent)
    deadline = time.monotonic() + limit_s
    try:
        while proc.poll() is None:
            if any(base.is_dir() and next(base.glob(pattern), None) is not None for base in (root, staging)):
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait()
                return True
            assert time.monotonic() < deadline, f"no {pattern} within {limit_s} s"
            time.sleep(0.0005)
        return False
    finally:
        if proc.poll() is None:
            proc.kill()


def _readable(root: Path) -> int:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(f"local/{root.name}", root=root, video_backend="pyav").num_episodes


def _check_point(tmp_path: Path, policy: Path, point: str) -> None:
    root = tmp_path / point / "first"
    root.parent.mkdir(parents=True)
    assert _kill_at(_record(root, policy, resume=False), root, POINTS[point]), f"qgf record finished before {point}"
    if root.exists():  # allowed only as a dataset LeRobotDataset reads
        assert _readable(root) >= 1, point
    out = subprocess.run(_record(root, policy, resume=True), capture_output=True, text=True, env=ENV, cwd=root.parent, timeout=600)
    assert out.returncode == 0 and "Traceback" not in out.stderr, (point, out.stderr[-3000:])
    assert _readable(root) >= 1
    assert not any(p.name.startswith(".") and p.is_dir() for p in root.parent.iterdir()), "a staging directory was left"


@pytest.mark.parametrize("point", FAST)
def test_a_first_episode_killed_leaves_nothing_or_a_readable_dataset(tiny_policy_dir, tmp_path, point):
    _check_point(tmp_path, tiny_policy_dir, point)


@pytest.mark.slow
@pytest.mark.parametrize("point", [p for p in POINTS if p not in FAST])
def test_a_first_episode_killed_at_every_point_leaves_nothing_or_a_readable_dataset(tiny_policy_dir, tmp_path, point):
    _check_point(tmp_path, tiny_policy_dir, point)


def test_a_staged_recording_is_not_a_session_for_align_or_report(tmp_path):
    """While a first episode is staged, data/raw holds only the hidden `.name.first-episode`: align and report skip it."""
    from recording_factory import make_recording

    from qgf_core.chunks.align import find_datasets
    from qgf_core.report.tally import _resolve_datasets
    from qgf_core.rollouts.recovery import staging_dir

    raw = tmp_path / "raw"
    done = make_recording(raw / "s1", [(10, "success")], policy=None)
    staged = make_recording(staging_dir(raw / "s2"), [(10, "success")], policy=None)
    assert staged.name == ".s2.first-episode"
    assert find_datasets([raw]) == [done]
    assert _resolve_datasets(None, tmp_path)[0] == [done]  # report's discovery under data/raw
