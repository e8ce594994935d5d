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
