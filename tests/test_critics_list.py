"""`qgf critics`: critics written by the real trainer on a tiny chunk store, listed newest first with every
quality figure, unfinished directories marked, in table, markdown and JSON."""

from __future__ import annotations

import json
import shutil

import pytest
from chunk_store_factory import POLICY, make_chunk_store
from typer.testing import CliRunner

from qgf_core.critic.configuration_critic import CriticConfig, IQLConfig

TINY = CriticConfig(dim_model=16, n_layers=1, n_heads=2, dim_feedforward=32)
QUALITY = {"auroc": 0.8125, "q_terminal_failure": -0.0312, "q_reward": 0.91, "action_spread": 0.00042, "val_chunks": 30,
           "q_timeout": None}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    import torch

    from qgf_core.critic_training.trainer import train_critic

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("critics_list")
    store = make_chunk_store(root / "chunks.h5", episodes=6, token_shape=(8, 16))
    for name, members in (("old", 1), ("new", 2)):
        train_critic(store, root / "critics" / name, root / "runs" / name, TINY, IQLConfig(epochs=1, members=members, seed=0),
                     device="cpu", show_progress=False)
    for name, created in (("old", "2026-12-01T10:00:00+00:00"), ("new", "2026-12-02T10:00:00+00:00")):
        path = root / "critics" / name / "config.json"
        config = json.loads(path.read_text())
        config["created_at"] = created  # two runs a second apart would tie; the order is what is tested
        if name == "new":
            config["quality"] = QUALITY  # as `qgf train` adds it
        path.write_text(json.dumps(config))
    # unfinished: weights never written (killed before the first save), and a run still training
    (root / "critics" / "killed").mkdir()
    shutil.copy(root / "critics" / "old" / "config.json", root / "critics" / "killed" / "config.json")
    shutil.copytree(root / "critics" / "old", root / "critics" / "running")
    path = root / "critics" / "running" / "config.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), "finished": False, "created_at": "2026-12-03T10:00:00+00:00"}))
    return root


def test_lists_newest_first_with_every_quality_figure(data):
    from qgf_core.critic_training.listing import list_critics, quality_keys

    entries = list_critics(data)
    by_name = {e.name: e for e in entries}
    assert [e.name for e in entries][:3] == ["running", "new", "old"]
    assert {e.name for e in entries} == {"running", "new", "old", "killed"}  # "killed" has no created_at: its mtime decides
    new, old = by_name["new"], by_name["old"]
    assert new.finished and old.finished and new.status == "ready"
    assert not by_name["killed"].finished and "model.safetensors" in by_name["killed"].status
    assert not by_name["running"].finished and "training has not ended" in by_name["running"].status
    trained = json.loads((data / "critics" / "new" / "config.json").read_text())
    assert (new.policy, new.members, new.selected_epoch, new.val_td_loss) == (POLICY["name"], 2, trained["selected_epoch"], trained["val_td_loss"])
    assert new.quality == QUALITY and old.quality == {}
    assert quality_keys(entries) == list(QUALITY)


def test_cli_table_markdown_and_json(data):
    from qgf_cli.main import app

    runner = CliRunner()
    table = runner.invoke(app, ["critics", "--data-dir", str(data), "--wide"])
    assert table.exit_code == 0, table.output
    text = table.output
    for header in ("auroc", "q_terminal_failure", "action_spread", "val TD loss"):
        assert header in text
    new_line = next(line for line in text.splitlines() if "│ new" in line)
    old_line = next(line for line in text.splitlines() if "│ old" in line)
    assert "0.8125" in new_line and "-0.0312" in new_line and "0.00042" in new_line and " 30 " in new_line
    step = json.loads((data / "critics" / "new" / "config.json").read_text()).get("selected_step")
    assert new_line.count("–") == 1 + (step is None)  # q_timeout is None (and the step, if this trainer does not record it)
    assert step is None or f" {step} " in new_line
    assert old_line.count("–") >= len(QUALITY)  # no quality at all
    assert "1 unfinished" not in text and "2 ready, 2 unfinished" in text
    assert text.index("running") < text.index("│ new") < text.index("│ old")

    compact = runner.invoke(app, ["critics", "--data-dir", str(data)], env={"COLUMNS": "80"})
    assert compact.exit_code == 0 and all(len(line) <= 80 for line in compact.output.splitlines()), compact.output
    new_line = next(line for line in compact.output.splitlines() if line.startswith("new "))
    assert "0.812" in new_line and "-0.031" in new_line and "0.910" in new_line and "action_spread" not in compact.output
    assert "killed: unfinished: no model.safetensors" in compact.output and " K " in compact.output  # "new" is a 2-member ensemble

    md = runner.invoke(app, ["critics", "--data-dir", str(data), "--format", "markdown"])
    assert md.exit_code == 0 and md.output.splitlines()[0].startswith("| critic | created | policy |")
    assert "| new | 2026-12-02 10:00:00 |" in md.output

    js = runner.invoke(app, ["critics", "--data-dir", str(data), "--format", "json"])
    payload = json.loads(js.output)
    assert [c["name"] for c in payload["critics"]][:3] == ["running", "new", "old"]
    assert payload["critics"][1]["quality"] == QUALITY and payload["critics"][1]["finished"] is True


def test_no_critics_and_bad_format(tmp_path):
    from qgf_cli.main import app
    from qgf_core.errors import QGFError

    empty = CliRunner().invoke(app, ["critics", "--data-dir", str(tmp_path)])
    assert empty.exit_code == 0 and "No critics under" in empty.output
    bad = CliRunner().invoke(app, ["critics", "--data-dir", str(tmp_path), "--format", "xml"])
    assert isinstance(bad.exception, QGFError) and "--format" in str(bad.exception)


def test_critics_scored_on_one_held_out_store(data, tmp_path):
    """--on measures every ready critic on the same store's validation episodes (exactly what `qgf train`
    measures on its own), leaves unfinished ones and critics of another policy unscored, and writes nothing."""
    from chunk_store_factory import make_chunk_store

    from qgf_cli.main import app
    from qgf_core.critic_training.quality import critic_quality

    held_out = make_chunk_store(tmp_path / "held_out.h5", episodes=8, token_shape=(8, 16), scene_repeats=2, val_every=2, seed=5)
    before = (data / "critics" / "new" / "config.json").read_text()
    result = CliRunner().invoke(app, ["critics", "--data-dir", str(data), "--on", str(held_out), "--format", "json"])
    assert result.exit_code == 0, result.output
    critics = {c["name"]: c for c in json.loads(result.stdout)["critics"]}
    for name in ("new", "old"):
        expected = {k: v for k, v in critic_quality(data / "critics" / name, held_out).items() if k != "_plot"}
        got = dict(critics[name]["quality"])
        # The listing flattens by_policy (frozen vs guided chunks) to "by_policy.frozen.<figure>"; this store has no guided session.
        assert set(expected["by_policy"]) == {"frozen"}
        flat = {k: v for k, v in expected.items() if k != "by_policy"}
        flat.update({f"by_policy.frozen.{k}": v for k, v in expected["by_policy"]["frozen"].items()})
        assert got == pytest.approx(flat, nan_ok=True)
        assert critics[name]["quality"]["same_obs_groups"] == 2  # the store's 2 validation scenes, not the critic's own
    assert critics["new"]["quality"] != QUALITY and critics["killed"]["quality"] == {} and critics["running"]["quality"] == {}
    assert (data / "critics" / "new" / "config.json").read_text() == before

    other = make_chunk_store(tmp_path / "other.h5", episodes=4, token_shape=(8, 16), policy={**POLICY, "fingerprint": "ffffffffffffffff"})
    mismatch = CliRunner().invoke(app, ["critics", "--data-dir", str(data), "--on", str(other), "--format", "json"])
    statuses = {c["name"]: c["status"] for c in json.loads(mismatch.stdout)["critics"]}
    assert "not scored on other.h5" in statuses["new"] and "0123456789abcdef" in statuses["new"] and "ffffffffffffffff" in statuses["new"]
    grid = make_chunk_store(tmp_path / "grid.h5", episodes=4, token_shape=(4, 16))
    statuses = {c["name"]: c["status"] for c in json.loads(CliRunner().invoke(app, ["critics", "--data-dir", str(data), "--on", str(grid), "--format", "json"]).stdout)["critics"]}
    assert "expects tokens (8, 16), the store holds (4, 16)" in statuses["new"]
    for bad, words in ((make_chunk_store(tmp_path / "bare.h5", episodes=4, with_tokens=False), "qgf extract"),
                       (make_chunk_store(tmp_path / "noval.h5", episodes=2, val_every=100), "no validation episodes")):
        refused = CliRunner().invoke(app, ["critics", "--data-dir", str(data), "--on", str(bad)])
        assert refused.exit_code != 0 and words in str(refused.exception)
    missing = CliRunner().invoke(app, ["critics", "--data-dir", str(data), "--on", str(tmp_path / "nope.h5")])
    assert missing.exit_code != 0 and "does not exist" in str(missing.exception)
