"""Hub-ready artifacts: strict JSON, no path of this machine, a model card, and a folder that loads back from a copy.

The hub is unreachable here, so "upload then download" is a copy of the folder to another place (what
`hf upload USER/REPO FOLDER` + `hf download USER/REPO --local-dir X` amounts to: the same files), read
back by lerobot's own loader; the model card's front matter is parsed by huggingface_hub's ModelCard.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from qgf_core.paths import shipped_critic_dir

TEXT_SUFFIXES = {".json", ".md", ".txt", ".csv"}


def _strict(path: Path):
    def refuse(token):
        raise AssertionError(f"{path} holds {token}: not strict JSON")

    return json.loads(path.read_text(), parse_constant=refuse)


def _check_folder(folder: Path, forbidden: list[str]) -> None:
    """Every JSON strict, no forbidden (machine-specific) string in any text file."""
    for path in folder.rglob("*"):
        if path.suffix == ".json":
            _strict(path)
        if path.suffix in TEXT_SUFFIXES:
            text = path.read_text()
            for bad in forbidden:
                assert bad not in text, f"{path.relative_to(folder)} names {bad}"


def _card(folder: Path) -> dict:
    from huggingface_hub import ModelCard

    card = ModelCard((folder / "README.md").read_text())
    for heading in ("## Intended use", "## Data"):
        assert heading in card.text, f"{folder}/README.md has no {heading!r}"
    return card.data.to_dict()


def test_the_shipped_critic_is_strict_json_without_paths_and_has_a_card():
    _check_folder(shipped_critic_dir(), ["/work/", "/root/", "/home/", "/tmp/"])
    meta = _card(shipped_critic_dir())
    assert meta["library_name"] == "qgf" and "critic" in meta["tags"]
    assert "AUROC" in (shipped_critic_dir() / "README.md").read_text()


def test_a_trained_monte_carlo_critic_is_strict_json_and_has_a_card(tmp_path):
    import torch
    from chunk_store_factory import make_chunk_store

    from qgf_core.critic.artifact import publishable
    from qgf_core.critic.configuration_critic import CriticConfig, IQLConfig
    from qgf_core.critic_training.trainer import train_critic

    torch.set_num_threads(1)
    store = make_chunk_store(tmp_path / "chunks.h5", episodes=6, token_shape=(8, 16))
    critic = tmp_path / "critics" / "mc"
    train_critic(store, critic, tmp_path / "runs" / "mc", CriticConfig(arch="mlp", dim_model=16, n_layers=1),
                 IQLConfig(steps=4, eval_every=2, target="mc", select_by="return"), device="cpu", show_progress=False)
    config = _strict(critic / "config.json")
    assert config["val_td_loss"] is None  # a Monte-Carlo critic has no TD loss: null, not NaN
    assert "library_name: qgf" in (critic / "README.md").read_text()

    # figures added afterwards (as quality's writer does, NaN where a figure does not apply) are made strict
    config["quality"] = {"auroc": 0.75, "same_obs_rank_accuracy": float("nan"), "val_chunks": 10, "val_episodes": 2}
    (critic / "config.json").write_text(json.dumps(config))
    publishable(critic)
    assert _strict(critic / "config.json")["quality"]["same_obs_rank_accuracy"] is None
    card = (critic / "README.md").read_text()
    assert "| AUROC of Q for eventual success, at matched phase | 0.750 |" in card and "nan" not in card.lower()


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    from qgf_core.guidance.configuration_guidance import GuidanceConfig
    from qgf_core.lerobot_policy.export import write_policy_folder
    from qgf_core.policy.loading import shipped_policy_dir

    out = tmp_path_factory.mktemp("export") / "guided"
    write_policy_folder(out, policy=str(shipped_policy_dir()), critic=shipped_critic_dir(), copy=True, device="cpu",
                        guidance=GuidanceConfig(beta=0.5))
    return out


def test_export_copy_is_complete_strict_and_names_nothing_of_this_machine(exported):
    from qgf_core.policy.loading import shipped_policy_dir

    repo = str(Path(__file__).resolve().parents[1])
    _check_folder(exported, [repo, str(exported.parent), str(shipped_policy_dir())])
    for part in ("config.json", "policy_preprocessor.json", "policy_postprocessor.json", "qgf_export.json", "README.md",
                 "smolvla/model.safetensors", "smolvla/config.json", "critic/model.safetensors", "critic/config.json",
                 "critic/README.md"):
        assert (exported / part).is_file(), f"the exported folder has no {part}"
    info = _strict(exported / "qgf_export.json")
    assert info["policy"]["path"] == "smolvla" and info["critic"]["path"] == "critic"
    assert _strict(exported / "critic" / "config.json")["policy"]["path"] is None
    meta = _card(exported)
    assert meta["library_name"] == "lerobot" and "qgf" in meta["tags"]
    assert "hf upload USER/REPO" in (exported / "README.md").read_text()


def test_a_copy_of_the_exported_folder_loads_back_in_lerobot_and_acts(exported, tmp_path):
    """`hf download` gives the same files in another place: lerobot's registry and loader take them as they are."""
    import lerobot_policy_qgf  # noqa: F401 - what lerobot's scripts import through register_third_party_plugins
    import torch
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    downloaded = tmp_path / "downloaded" / "guided"
    shutil.copytree(exported, downloaded)
    cfg = PreTrainedConfig.from_pretrained(str(downloaded))
    cfg.pretrained_path = downloaded
    policy = get_policy_class(cfg.type).from_pretrained(str(downloaded), config=cfg)
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(downloaded))
    assert policy.critic is not None and policy.config.guidance.beta == 0.5
    g = torch.Generator().manual_seed(0)
    batch = {"observation.images.body": torch.rand(1, 3, 64, 64, generator=g), "observation.images.wrist": torch.rand(1, 3, 64, 64, generator=g),
             "observation.state": torch.randn(1, 8, generator=g), "task": ["put the water bottle into the box"]}
    with torch.inference_mode():
        action = post(policy.select_action(pre(batch)))
    assert action.shape == (1, 8) and all(math.isfinite(float(v)) for v in action.flatten())


# --- qgf push: the hub's file selection into a local folder (the hub is unreachable here), loaded back ---------


def _tree(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_pushing_the_shipped_critic_to_a_local_folder_then_serving_it(tmp_path, tiny_observation):
    """`qgf push CRITIC --to-dir D` writes what `upload_folder` would send; `qgf serve --critic D` serves a guided chunk."""
    from qgf_core.hub import push
    from qgf_core.serve import ServeConfig
    from qgf_core.serve.client import RemoteChunkSource
    from qgf_core.serve.server import start_server

    before = _tree(shipped_critic_dir())
    pushed = Path(push(shipped_critic_dir(), to_dir=tmp_path / "hub" / "qgf-critic", say=lambda line: None))
    assert _tree(shipped_critic_dir()) == before  # the source folder is never changed
    assert set(_tree(pushed)) == set(before) and _tree(pushed)["model.safetensors"] == before["model.safetensors"]
    _check_folder(pushed, ["/work/", "/root/", "/home/", "/tmp/"])

    running = start_server(ServeConfig(port=0, critic=str(pushed), log_path=tmp_path / "serve.jsonl", log_every=0, device="cpu"),
                           say=lambda line: None)
    try:
        with RemoteChunkSource(running.address) as remote:
            chunk = remote.next_chunk(tiny_observation, "put the water bottle into the box")
        assert chunk.actions.shape == (50, 8) and np.isfinite(chunk.actions).all()
        from qgf_core.critic.artifact import critic_identity

        assert running.servicer.served()["critic"]["fingerprint"] == critic_identity(shipped_critic_dir())["fingerprint"]
    finally:
        running.stop()


def test_pushing_an_exported_folder_locally_then_lerobot_and_qgf_serve_load_it(exported, tmp_path, tiny_observation):
    """The pushed export folder loads in lerobot (registry + loader) and `qgf serve --policy FOLDER` serves it guided,
    at the folder's own guidance (beta 0.5), in a real `qgf serve` process on loopback."""
    from lerobot.configs.policies import PreTrainedConfig
    from test_serve import _start_serve_process

    from qgf_core.hub import push
    from qgf_core.serve.client import RemoteChunkSource

    pushed = Path(push(exported, to_dir=tmp_path / "hub" / "qgf-guided", say=lambda line: None))
    assert set(_tree(pushed)) == set(_tree(exported))
    cfg = PreTrainedConfig.from_pretrained(str(pushed))
    assert cfg.type == "qgf" and cfg.guidance.beta == 0.5

    proc, address, lines = _start_serve_process(["--policy", str(pushed), "--port", "0", "--device", "cpu", "--log-file",
                                                 str(tmp_path / "serve.jsonl"), "--log-every", "0"], tmp_path, wait_s=180)
    try:
        assert address, "".join(lines)
        said = "".join(lines)
        assert "Policy folder" in said and "the folder's own guidance" in said and "beta 0.5" in said
        with RemoteChunkSource(address) as remote:
            assert remote.next_chunk(tiny_observation, "put the water bottle into the box").actions.shape == (50, 8)
        proc.send_signal(2)
        proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0


def test_push_refuses_what_the_hub_should_not_get(tmp_path):
    from qgf_core.errors import QGFError
    from qgf_core.hub import push

    with pytest.raises(QGFError, match="neither a critic directory nor"):
        push(tmp_path, to_dir=tmp_path / "out", say=lambda line: None)
    linked = tmp_path / "linked"  # an export without --copy names its parts by this machine's paths
    linked.mkdir()
    (linked / "config.json").write_text(json.dumps({"type": "qgf", "smolvla": str(tmp_path / "smolvla"), "critic": None}))
    (linked / "README.md").write_text("---\nlibrary_name: lerobot\n---\n# x\n")
    with pytest.raises(QGFError, match="--copy"):
        push(linked, to_dir=tmp_path / "out", say=lambda line: None)
    assert not (tmp_path / "out").exists()  # nothing half-written
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "keep.txt").write_text("mine")
    with pytest.raises(QGFError, match="nothing is written over"):
        push(shipped_critic_dir(), to_dir=tmp_path / "taken", say=lambda line: None)
    assert (tmp_path / "taken" / "keep.txt").read_text() == "mine"
    with pytest.raises(QGFError, match="one of the two"):
        push(shipped_critic_dir(), say=lambda line: None)
