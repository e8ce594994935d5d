"""Campaign paths of `qgf record`: decision frames only, batched decisions, worker processes.

Each records the same seeds as the serial every-frame path (a real tiny SmolVLA in the real
simulator, 3 s episodes replanned every 20 actions) and compares what matters downstream: outcomes,
the decision frames' images, states and chunks, and the chunk store `qgf align` makes of them.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

TIMEOUT_S = 3.0
REPLAN = 20
EPISODES = 3
SEED = 11


def qgf(*args):
    from qgf_cli.main import app

    result = CliRunner().invoke(app, [str(a) for a in args], catch_exceptions=True)
    return result


def record(root: Path, policy_dir: Path, *extra) -> Path:
    result = qgf("record", "--out", root, "--policy", policy_dir, "--timeout-s", f"{TIMEOUT_S:g}", "--replan-every", REPLAN,
                 "--device", "cpu", "--episodes", EPISODES, "--seed", SEED, *extra)
    assert result.exit_code == 0, result.output + repr(result.exception)
    return root


def read(root: Path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(f"local/{root.name}", root=root, video_backend="pyav")


def columns(ds) -> dict[str, np.ndarray]:
    hf = ds.hf_dataset.with_format("numpy")
    out = {k: np.asarray(hf[k]) for k in ("episode_index", "frame_index", "observation.state", "action", "chunk.actions")}
    out["produced"] = np.asarray(hf["chunk.produced"]).reshape(-1) > 0.5
    out["wrist"] = np.stack([np.asarray(im) for im in ds.hf_dataset["observation.images.wrist"]])
    if "control_step" in hf.column_names:
        out["control_step"] = np.asarray(hf["control_step"]).reshape(-1)
    return out


def episodes(root: Path) -> list[tuple]:
    session = json.loads((root / "qgf_session.json").read_text())
    return [(e["seed"], e["sim_outcome"], e["steps"]) for e in session["episodes"]]


@pytest.fixture(scope="module")
def serial_all(tmp_path_factory, tiny_policy_dir):
    """Today's path: every frame stored, one episode at a time."""
    import torch

    torch.set_num_threads(1)
    return record(tmp_path_factory.mktemp("campaign") / "all", tiny_policy_dir)


@pytest.fixture(scope="module")
def decisions(tmp_path_factory, tiny_policy_dir):
    return record(tmp_path_factory.mktemp("campaign") / "decisions", tiny_policy_dir, "--frames", "decisions")


def test_decision_frames_are_the_full_recordings_decisions(serial_all, decisions):
    """--frames decisions renders and stores only where the policy decided: the same episodes (outcome
    and length per seed), and its frames are exactly the full recording's chunk frames."""
    assert episodes(decisions) == episodes(serial_all)
    full, dec = columns(read(serial_all)), columns(read(decisions))
    picked = full["produced"]
    assert dec["produced"].all() and picked.sum() == len(dec["produced"]) == EPISODES * 3  # frames 0, 20, 40
    for key in ("episode_index", "observation.state", "action", "chunk.actions", "wrist"):
        assert np.array_equal(full[key][picked], dec[key]), key
    assert np.array_equal(full["frame_index"][picked], dec["control_step"])
    session = json.loads((decisions / "qgf_session.json").read_text())
    assert session["frames"] == "decisions" and [e["frames"] for e in session["episodes"]] == [3] * EPISODES


def test_decision_frames_align_to_the_same_chunk_store(serial_all, decisions, tiny_policy_dir, tmp_path):
    """`qgf align` reads both into the same chunk examples: states, chunks, images, frame indices,
    rewards, terminals and next-observation links (only the dataset name differs)."""
    import h5py

    stores = []
    for root in (serial_all, decisions):
        out = tmp_path / f"{root.name}.h5"
        result = qgf("align", root, "--out", out, "--policy", tiny_policy_dir, "--val-episodes", "1")
        assert result.exit_code == 0, result.output + repr(result.exception)
        stores.append(out)

    def contents(path):
        out = {}
        with h5py.File(path) as f:
            f.visititems(lambda name, obj: out.__setitem__(name, obj[()]) if isinstance(obj, h5py.Dataset) else None)
        return out

    a, b = contents(stores[0]), contents(stores[1])
    assert set(a) == set(b)
    differ = [k for k in a if not np.array_equal(a[k], b[k], equal_nan=a[k].dtype.kind == "f")]
    assert differ == ["episodes/dataset"], differ
    assert {bytes(x) for x in a["episodes/dataset"]} == {b"all"} and {bytes(x) for x in b["episodes/dataset"]} == {b"decisions"}


def test_label_and_report_read_a_decision_frames_session(decisions, tmp_path):
    listed = qgf("label", decisions, "--list")
    assert listed.exit_code == 0, listed.output
    assert listed.output.count("timeout") + listed.output.count("success") + listed.output.count("failure") >= EPISODES
    report = qgf("report", decisions)
    assert report.exit_code == 0, report.output + repr(report.exception)
    assert "baseline" in report.output


def test_resume_keeps_the_frame_mode(decisions, tiny_policy_dir):
    result = qgf("record", "--out", decisions, "--policy", tiny_policy_dir, "--timeout-s", f"{TIMEOUT_S:g}",
                 "--replan-every", REPLAN, "--device", "cpu", "--episodes", 1, "--resume")
    from qgf_core.errors import QGFError

    assert isinstance(result.exception, QGFError) and "--frames 'decisions'" in str(result.exception), repr(result.exception)


def test_batched_and_worker_paths_record_the_serial_episodes(serial_all, tiny_policy_dir, tmp_path):
    """--batch 3 (three episodes in flight, decisions in one policy call) and --workers 2 --batch 2 give
    each episode its own noise generator: the same outcomes, and chunks equal to the serial ones up to
    the float rounding of batched matrix products (the first chunk of each episode, before any
    difference can feed back through the physics, within 1e-4)."""
    serial = columns(read(serial_all))
    for name, extra in (("batched", ("--batch", 3)), ("workers", ("--workers", 2, "--batch", 2))):
        root = record(tmp_path / name, tiny_policy_dir, "--frames", "all", *extra)
        assert episodes(root) == episodes(serial_all), name
        other = columns(read(root))
        assert np.array_equal(other["episode_index"], serial["episode_index"]), name
        first = np.flatnonzero(serial["frame_index"] == 0)
        gap = np.abs(other["chunk.actions"][first] - serial["chunk.actions"][first]).max()
        assert gap < 1e-4, (name, gap)
        assert np.array_equal(other["wrist"][first], serial["wrist"][first]), name  # the same scenes


def test_batched_lanes_do_not_depend_on_their_neighbours(tiny_policy, tiny_observation):
    """An observation's chunk comes from its own generator: alone or beside another, the same noise."""
    import torch

    from qgf_core.rollouts.sources import LocalPolicySource

    source = LocalPolicySource(tiny_policy)
    alone, paired = source.fork(), [source.fork(), source.fork()]
    alone.start_episode(5)
    paired[0].start_episode(99)
    paired[1].start_episode(5)
    other = dict(tiny_observation, **{"observation.state": np.zeros(8, np.float32)})
    a = source.next_chunks([alone], [tiny_observation], "task")[0]
    b = source.next_chunks(paired, [other, tiny_observation], "task")[1]
    assert np.abs(a.chunk - b.chunk).max() < 1e-4
    with pytest.raises(ValueError, match="one generator per observation"):
        tiny_policy.sample_chunks([tiny_observation], [torch.Generator(), torch.Generator()])
