"""`kill PID` (SIGTERM) stops a background `qgf record` like Ctrl-C: finished episodes are kept, one line
says so, the exit code is 130, and `--resume` carries on from there.

A shell-started background job ignores SIGINT, so SIGTERM is how a long evaluation campaign is stopped;
this runs the real `qgf record` process (simulator, tiny SmolVLA) and signals it mid-run.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}


def _finished(root: Path) -> list[int]:
    try:
        return [e["episode_index"] for e in json.loads((root / "qgf_session.json").read_text())["episodes"]]
    except (FileNotFoundError, json.JSONDecodeError, KeyError):  # not written yet, or being replaced
        return []


def test_sigterm_keeps_finished_episodes_and_resume_continues(tmp_path, tiny_policy_dir):
    from qgf_core.rollouts.dataset import open_dataset
    from qgf_core.rollouts.labels import read_labels

    data, root = tmp_path / "data", tmp_path / "data" / "raw" / "bg"
    cmd = [sys.executable, "-m", "qgf_cli.main", "record", "--data-dir", str(data), "--name", "bg", "--policy", str(tiny_policy_dir),
           "--timeout-s", "1", "--replan-every", "10", "--device", "cpu", "--seed", "300", "--episodes", "1000"]
    proc = subprocess.Popen(cmd, cwd=tmp_path, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 600
        while len(_finished(root)) < 2 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        assert len(_finished(root)) >= 2, proc.communicate(timeout=60)[0][-3000:]
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, out[-3000:]
    assert "Interrupted; finished work kept: " in out and "Traceback" not in out, out[-3000:]

    kept = _finished(root)
    assert kept == list(range(len(kept))) and len(kept) < 1000  # stopped early, no hole in the episode indices
    assert sorted(read_labels(root)) == kept  # every kept episode is labelled, nothing half-written is
    assert open_dataset(root).meta.total_episodes == len(kept)  # lerobot reads exactly those episodes

    resumed = subprocess.run([*cmd[:-1], "1", "--resume"], cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    session = json.loads((root / "qgf_session.json").read_text())
    assert [e["episode_index"] for e in session["episodes"]] == list(range(len(kept) + 1))
    assert session["episodes"][-1]["seed"] == 300 + len(kept)  # the resumed episode gets the next seed
    assert open_dataset(root).meta.total_episodes == len(kept) + 1
