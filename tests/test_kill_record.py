"""Kill harness: `qgf record` (simulator, tiny SmolVLA) is SIGKILLed at many points, most of them inside
lerobot's writes of an episode, then resumed; no episode it reported finished may be lost or changed.

Each kill point is (what to watch, which occurrence in this run, delay after it appears). The harness
polls the dataset directory every ~0.5 ms and sends SIGKILL `delay` seconds after the watched event:
a new `data/chunk-*/file-*.parquet` (the frames of an episode, footer written last), a new
`meta/episodes/chunk-*/file-*.parquet` (its metadata row), `meta/info.json` appearing or being
rewritten, `qgf_labels.json` / `qgf_session.json` being replaced. Occurrence 2 lets one episode of
the run finish first, so every run both keeps a finished episode and tears the next one.

After each kill the harness reads what the recorder had reported finished (the episodes listed in
`qgf_session.json`, its last write per episode) and snapshots their frames straight from the parquet
files; it classifies the torn state with `scan_recording`; then the next run resumes (and is killed
at the next point). At the end: every reported episode is in the dataset LeRobotDataset reads offline,
frame for frame as snapshotted and equal to an uninterrupted recording with the same seed, and
labels / session / metadata agree. The summary (kill points, torn states hit, episodes lost) is
printed and written to kill_summary.json in the test's tmp dir.

    pytest -m slow tests/test_kill_record.py -s
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

SEED = 11
TIMEOUT_S = 1.0  # 15 frames per episode
IMAGE_SIZE = 32  # the tiny policy resizes with padding to its 64 px, so 32 px cameras work
TOTAL = 16  # episodes in the finished recording (at least; the last, unkilled run records two or more)
KILL_POINTS = [
    ("info", 1, 0.0),  # meta/info.json just created, qgf_session.json not yet (failure 4)
    ("data", 2, 0.0), ("data", 2, 0.001), ("data", 2, 0.003), ("data", 2, 0.006), ("data", 2, 0.010),
    ("data", 2, 0.020), ("data", 2, 0.050),  # inside / right after the frames parquet (failure 3)
    ("meta", 2, 0.0), ("meta", 2, 0.001), ("meta", 2, 0.003),  # inside the metadata parquet (failure 2)
    ("info_change", 2, 0.0), ("info_change", 2, 0.002),  # info.json counts the episode, metadata not yet written
    ("labels", 2, 0.0),  # labelled, not in the session yet
    ("session", 2, 0.0),  # right after an episode was reported
]


def qgf_record(root: Path, policy: Path, episodes: int, *, resume: bool, log: Path) -> subprocess.Popen:
    args = [sys.executable, "-m", "qgf_cli.main", "record", "--out", str(root), "--policy", str(policy),
            "--timeout-s", f"{TIMEOUT_S:g}", "--image-size", str(IMAGE_SIZE), "--device", "cpu",
            "--episodes", str(episodes), "--seed", str(SEED)]
    if resume:
        args.append("--resume")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1", "COLUMNS": "200"}
    return subprocess.Popen(args, stdout=log.open("w"), stderr=subprocess.STDOUT, env=env)


class Watch:
    """Counts occurrences of one kind of event in a dataset directory."""

    def __init__(self, root: Path, kind: str):
        self.root, self.kind = root, kind
        self.seen = self._files() if kind in ("data", "meta") else set()
        self.last = self._stamp()
        self.count = 0

    def _files(self) -> set[str]:
        base = self.root / ("data" if self.kind == "data" else "meta/episodes")
        found = set()
        try:
            for chunk in os.scandir(base):
                for f in os.scandir(chunk.path):
                    found.add(f.path)
        except (FileNotFoundError, NotADirectoryError):
            pass
        return found

    def _stamp(self):
        name = {"info": "meta/info.json", "info_change": "meta/info.json", "labels": "qgf_labels.json", "session": "qgf_session.json"}.get(self.kind)
        if name is None:
            return None
        try:
            st = os.stat(self.root / name)
        except FileNotFoundError:
            return None
        return (st.st_ino, st.st_mtime_ns, st.st_size)

    def poll(self) -> bool:
        """True when a new occurrence happened since the last poll."""
        if self.kind in ("data", "meta"):
            now = self._files()
            new = now - self.seen
            self.seen = now
            self.count += len(new)
            return bool(new)
        stamp = self._stamp()
        if self.kind == "info":
            fired = stamp is not None and self.last is None
        else:
            fired = stamp is not None and stamp != self.last
        self.last = stamp
        self.count += fired
        return fired


def run_until(proc: subprocess.Popen, root: Path, kind: str, occurrence: int, delay: float, limit_s: float = 900) -> bool:
    """SIGKILL `proc` `delay` s after the `occurrence`-th event of `kind`; False if it ended first."""
    watch = Watch(root, kind)
    deadline = time.monotonic() + limit_s
    while proc.poll() is None:
        if watch.poll() and watch.count >= occurrence:
            if delay:
                time.sleep(delay)
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
            return True
        if time.monotonic() > deadline:
            proc.kill()
            raise AssertionError(f"qgf record ran past {limit_s} s without a {kind} event")
        time.sleep(0.0005)
    return False


def reported(root: Path) -> list[int]:
    """Episodes the recorder had reported finished: qgf_session.json is its last write per episode."""
    path = root / "qgf_session.json"
    if not path.exists():
        return []
    return [e["episode_index"] for e in json.loads(path.read_text())["episodes"]]


def episode_frames(root: Path, episode: int) -> dict:
    """One episode's rows straight from its parquet files (no lerobot), as arrays plus an image digest."""
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    for meta in sorted((root / "meta" / "episodes").glob("*/*.parquet")):
        rows = pq.read_table(meta, columns=["episode_index", "data/chunk_index", "data/file_index"]).to_pylist()
        for row in rows:
            if row["episode_index"] == episode:
                data = root / f"data/chunk-{row['data/chunk_index']:03d}/file-{row['data/file_index']:03d}.parquet"
                table = pq.read_table(data)
                table = table.filter(pc.equal(table.column("episode_index"), episode))
                digest = hashlib.sha256()
                for key in ("observation.images.body", "observation.images.wrist"):
                    for image in table.column(key).to_pylist():
                        digest.update(image["bytes"])
                return {
                    "state": np.asarray(table.column("observation.state").to_pylist(), np.float32),
                    "action": np.asarray(table.column("action").to_pylist(), np.float32),
                    "frame_index": table.column("frame_index").to_pylist(),
                    "images": digest.hexdigest(),
                }
    raise AssertionError(f"episode {episode} has no metadata row in {root}")


def torn_state(root: Path) -> str:
    """What the kill left, in words (for the summary)."""
    from qgf_core.rollouts.recovery import scan_recording

    if not (root / "meta" / "info.json").exists():
        return "nothing on disk yet"
    scan = scan_recording(root)
    parts = [f"{Path(rel).parts[0] if not rel.startswith('meta') else 'meta'} parquet {why.split(' (')[0]}" for rel, why in scan.torn.items()]
    if scan.orphans:
        parts.append("frames without metadata")
    if scan.info_problem:
        parts.append(scan.info_problem)
    info = scan.info or {}
    if int(info.get("total_episodes", 0)) > len(scan.rows):
        parts.append("info.json ahead of the metadata")
    if scan.session is None:
        parts.append("info.json without session")
    elif scan.first_bad and "label" in scan.first_bad:
        parts.append("saved but unlabelled")
    elif scan.session is not None and len(scan.session.episodes) < scan.complete:
        parts.append("labelled but not in the session")
    return ", ".join(parts) or "clean (between writes)"


@pytest.mark.slow
def test_kill_record_at_many_points_loses_no_finished_episode(tmp_path, tiny_policy_dir):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from qgf_core.rollouts.recovery import check_consistency

    root = tmp_path / "killed"
    snapshots: dict[int, dict] = {}
    points = []
    for n, (kind, occurrence, delay) in enumerate(KILL_POINTS):
        before = torn_state(root) if root.exists() else "nothing on disk yet"
        log = tmp_path / f"run-{n:02d}.log"
        have = len(reported(root))
        proc = qgf_record(root, tiny_policy_dir, 3, resume=root.exists(), log=log)
        killed = run_until(proc, root, kind, occurrence, delay)
        output = log.read_text()
        assert "Traceback" not in output, output
        if before != "nothing on disk yet" and "clean" not in before and "without session" not in before:
            assert "Dropped episode" in output or "rebuilt" in output, (before, output)  # the resume said what it rolled back
        state = torn_state(root)
        for e in reported(root):  # every reported episode, snapshotted once, must never change afterwards
            frames = episode_frames(root, e)
            if e in snapshots:
                np.testing.assert_array_equal(frames["state"], snapshots[e]["state"])
                assert frames["images"] == snapshots[e]["images"], f"episode {e} changed after kill point {n}"
            else:
                snapshots[e] = frames
        points.append({"point": n, "kind": kind, "occurrence": occurrence, "delay_ms": delay * 1000, "killed": killed,
                       "reported_before": have, "reported_after": len(reported(root)), "left": state,
                       "rolled_back": [line for line in output.splitlines() if line.startswith(("Dropped", "Episode", "/", "Removed"))]})
        print(f"kill point {n:2d} {kind:>11} #{occurrence} +{delay * 1000:4.0f} ms: killed={killed}, "
              f"reported {have} -> {len(reported(root))}, left: {state}", flush=True)

    remaining = max(2, TOTAL - len(reported(root)))  # the last run is not killed: it must record at least two
    total = len(reported(root)) + remaining
    log = tmp_path / "final.log"
    final = qgf_record(root, tiny_policy_dir, remaining, resume=True, log=log)
    assert final.wait(timeout=1800) == 0, log.read_text()
    assert f"Recorded {remaining} episode(s)" in " ".join(log.read_text().split())

    reference = tmp_path / "reference"
    ref = qgf_record(reference, tiny_policy_dir, total, resume=False, log=tmp_path / "reference.log")
    assert ref.wait(timeout=1800) == 0, (tmp_path / "reference.log").read_text()

    dataset = LeRobotDataset(f"local/{root.name}", root=root, video_backend="pyav")  # offline, from disk
    assert dataset.num_episodes == total == len(reported(root))
    lost = []
    for e, snap in sorted(snapshots.items()):
        start, stop = int(dataset.meta.episodes[e]["dataset_from_index"]), int(dataset.meta.episodes[e]["dataset_to_index"])
        states = np.stack([dataset[i]["observation.state"].numpy() for i in range(start, stop)])
        if states.shape != snap["state"].shape or not np.array_equal(states, snap["state"]) \
                or episode_frames(root, e)["images"] != snap["images"]:
            lost.append(e)
    for e in range(total):  # rolled-back episodes were recorded again exactly as an uninterrupted run records them
        mine, theirs = episode_frames(root, e), episode_frames(reference, e)
        np.testing.assert_array_equal(mine["state"], theirs["state"], err_msg=f"episode {e}")
        np.testing.assert_array_equal(mine["action"], theirs["action"], err_msg=f"episode {e}")
        assert mine["frame_index"] == list(range(len(mine["frame_index"])))
    check = check_consistency(root)
    assert check.ok, check.problems
    summary = {"kill_points": len(points), "killed": sum(p["killed"] for p in points), "finished_reported": len(snapshots),
               "finished_lost": len(lost), "torn_states": sorted({p["left"] for p in points}), "points": points}
    (tmp_path / "kill_summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps({k: v for k, v in summary.items() if k != "points"}, indent=2))
    assert lost == []
