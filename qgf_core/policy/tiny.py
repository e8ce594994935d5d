"""Build a SmolVLA fully offline: a small SmolVLM config, a byte-level tokenizer, and lerobot processors.

lerobot's `SmolVLMWithExpertModel` reads `AutoConfig` / `AutoProcessor` from `config.vlm_model_name`
and the tokenizer step reads `AutoTokenizer` from the same name. Any local directory with those files
works, so the project ships one (`qgf_core/assets/tiny_vlm/`: tokenizer + processor + the default
tiny config) and every checkpoint this module saves carries its own copy in `<checkpoint>/tiny_vlm/`
(a few KB) with its own sizes. The saved `config.json` and `policy_preprocessor.json` name that
directory relatively (`"tiny_vlm"`); `qgf_core.policy.loading.load_policy` resolves it to
`<checkpoint>/tiny_vlm` (falling back to the packaged copy), so no machine path is ever written.

Sizes: visual tokens per camera = (image_size / patch_size)^2 / scale_factor^2, so the defaults
(64 px, patch 8, scale 1) give 64 tokens per camera and z of shape (128, text_hidden) for two cameras.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from qgf_core.errors import QGFError

TINY_VLM_DIRNAME = "tiny_vlm"
"""Name of the VLM directory inside a checkpoint, and the relative `vlm_model_name` saved in it."""

DEFAULT_TASK = "put the water bottle into the box"
STD_FLOOR = 1e-2
"""Lower bound applied to normalization std (a near-constant joint would otherwise blow up)."""

SPECIAL_TOKENS = {
    "pad_token": "<pad>",
    "end_of_utterance_token": "<end_of_utterance>",
    "fake_image_token": "<fake_token_around_image>",
    "global_image_token": "<global-img>",
    "image_token": "<image>",
}
# Files of the shipped VLM directory that do not depend on the model's sizes.
_SIZE_FREE_FILES = ("tokenizer.json", "tokenizer_config.json", "processor_config.json", "chat_template.jinja")


@dataclass(frozen=True)
class VLMSizes:
    """Architecture of the SmolVLM backbone written to `<dir>/config.json`."""

    image_size: int = 64  # square input resolution of the vision encoder (= resize_imgs_with_padding)
    patch_size: int = 8  # vision patch size in pixels
    scale_factor: int = 1  # pixel-shuffle factor of the connector (tokens divided by its square)
    text_hidden: int = 64  # hidden width D of the text model (and of the visual tokens z)
    text_layers: int = 4  # text decoder layers kept (SmolVLA's num_vlm_layers)
    text_total_layers: int | None = None  # layers in the config before truncation (None: text_layers)
    text_heads: int = 4  # attention heads of the text model
    text_kv_heads: int = 2  # key/value heads of the text model
    text_intermediate: int | None = None  # MLP width of the text model (None: 4 * text_hidden)
    vocab_size: int | None = None  # text embedding rows (None: the tokenizer's size)
    vision_hidden: int = 32  # hidden width of the vision encoder
    vision_layers: int = 2  # vision encoder layers
    vision_heads: int = 2  # vision attention heads
    vision_intermediate: int | None = None  # vision MLP width (None: 4 * vision_hidden)

    @property
    def tokens_per_camera(self) -> int:
        return (self.image_size // self.patch_size) ** 2 // self.scale_factor**2


SMOLVLA_BASE_SIZES = VLMSizes(
    image_size=512, patch_size=16, scale_factor=4, text_hidden=960, text_layers=16, text_total_layers=32,
    text_heads=15, text_kv_heads=5, text_intermediate=2560, vocab_size=49280, vision_hidden=768,
    vision_layers=12, vision_heads=12, vision_intermediate=3072,
)
"""SmolVLM2-500M numbers as smolvla_base uses them (16 of 32 text layers kept); random weights only."""


def packaged_tiny_vlm_dir() -> Path:
    """The VLM directory shipped inside the package (tokenizer, processor, default tiny config)."""
    return Path(__file__).resolve().parent.parent / "assets" / TINY_VLM_DIRNAME


def _byte_level_tokenizer():
    """A 256-symbol byte-level tokenizer plus SmolVLM's special tokens (no merges: one token per byte)."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    vocab = {c: i for i, c in enumerate(sorted(pre_tokenizers.ByteLevel.alphabet()))}
    tk = Tokenizer(models.BPE(vocab=vocab, merges=[]))
    tk.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False)
    tk.decoder = decoders.ByteLevel()
    tk.add_special_tokens(list(SPECIAL_TOKENS.values()))
    extra = {k: v for k, v in SPECIAL_TOKENS.items() if k != "pad_token"}
    return PreTrainedTokenizerFast(
        tokenizer_object=tk,
        pad_token=SPECIAL_TOKENS["pad_token"],
        eos_token=SPECIAL_TOKENS["end_of_utterance_token"],
        extra_special_tokens=extra,
    )


def vlm_config(sizes: VLMSizes, vocab_size: int, image_token_id: int, pad_token_id: int):
    """A transformers `SmolVLMConfig` (Llama-style text, SigLIP-style vision) for these sizes."""
    from transformers import SmolVLMConfig

    text = {
        "model_type": "llama",
        "hidden_size": sizes.text_hidden,
        "intermediate_size": sizes.text_intermediate or 4 * sizes.text_hidden,
        "num_hidden_layers": sizes.text_total_layers or sizes.text_layers,
        "num_attention_heads": sizes.text_heads,
        "num_key_value_heads": sizes.text_kv_heads,
        "head_dim": sizes.text_hidden // sizes.text_heads,
        "vocab_size": sizes.vocab_size or vocab_size,
        "max_position_embeddings": 8192,
        "rms_norm_eps": 1e-5,
        "pad_token_id": pad_token_id,
    }
    vision = {
        "hidden_size": sizes.vision_hidden,
        "intermediate_size": sizes.vision_intermediate or 4 * sizes.vision_hidden,
        "num_hidden_layers": sizes.vision_layers,
        "num_attention_heads": sizes.vision_heads,
        "image_size": sizes.image_size,
        "patch_size": sizes.patch_size,
    }
    return SmolVLMConfig(
        text_config=text, vision_config=vision, scale_factor=sizes.scale_factor,
        image_token_id=image_token_id, pad_token_id=pad_token_id,
    )


def write_vlm_dir(out_dir: str | Path, sizes: VLMSizes | None = None) -> Path:
    """Write a complete VLM directory (config + tokenizer + processor) that AutoConfig/AutoProcessor read.

    Tokenizer and processor files come from the packaged `tiny_vlm` (so every checkpoint tokenizes the
    same way); only `config.json` depends on `sizes`.
    """
    from transformers import AutoTokenizer

    sizes = sizes or VLMSizes()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    src = packaged_tiny_vlm_dir()
    if not (src / "tokenizer.json").is_file():
        raise QGFError(f"The packaged tiny VLM files are missing from {src}; reinstall qgf.")
    for name in _SIZE_FREE_FILES:
        if (src / name).is_file():
            shutil.copyfile(src / name, out / name)
    tok = AutoTokenizer.from_pretrained(str(out))
    cfg = vlm_config(sizes, len(tok), tok.image_token_id, tok.pad_token_id)
    cfg.save_pretrained(str(out))
    return out


def regenerate_packaged_assets(out_dir: str | Path | None = None) -> Path:
    """(Re)create the shipped `tiny_vlm` files from code: tokenizer, SmolVLM processor, default config.

    Run once by the project to produce `qgf_core/assets/tiny_vlm/`; tests regenerate into a temporary
    directory and compare, so the shipped files cannot drift from this code.
    """
    from transformers import SmolVLMImageProcessor, SmolVLMProcessor, SmolVLMVideoProcessor

    out = Path(out_dir) if out_dir is not None else packaged_tiny_vlm_dir()
    out.mkdir(parents=True, exist_ok=True)
    sizes = VLMSizes()
    tok = _byte_level_tokenizer()
    image_processor = SmolVLMImageProcessor(
        do_resize=False, do_image_splitting=False, max_image_size={"longest_edge": sizes.image_size},
        size={"longest_edge": sizes.image_size},
    )
    processor = SmolVLMProcessor(
        image_processor=image_processor, tokenizer=tok, video_processor=SmolVLMVideoProcessor(),
        image_seq_len=sizes.tokens_per_camera,
    )
    processor.save_pretrained(str(out))
    vlm_config(sizes, len(tok), tok.image_token_id, tok.pad_token_id).save_pretrained(str(out))
    return out


def _clamped_stats(dataset_stats: Mapping[str, Mapping[str, Any]] | None, state_dim: int, action_dim: int):
    """Normalization statistics as float32 tensors, std clamped from below by STD_FLOOR; unit by default."""
    import torch

    dims = {"observation.state": state_dim, "action": action_dim}
    stats = {}
    for key, dim in dims.items():
        given = (dataset_stats or {}).get(key)
        if given is None:
            mean, std = torch.zeros(dim), torch.ones(dim)
        else:
            if "mean" not in given or "std" not in given:
                raise QGFError(f"dataset_stats[{key!r}] needs both 'mean' and 'std'; add the missing one.")
            mean = torch.as_tensor(given["mean"], dtype=torch.float32).reshape(-1)
            std = torch.as_tensor(given["std"], dtype=torch.float32).reshape(-1)
            if mean.numel() != dim or std.numel() != dim:
                raise QGFError(
                    f"dataset_stats[{key!r}] has {mean.numel()} means and {std.numel()} stds but the policy has "
                    f"{dim} dimensions; compute the statistics over the right feature."
                )
        stats[key] = {"mean": mean.float(), "std": std.float().clamp_min(STD_FLOOR)}
    return stats


def smolvla_config(
    vlm_dir: str | Path,
    sizes: VLMSizes,
    *,
    cameras: tuple[str, ...] = ("body", "wrist"),
    state_dim: int = 8,
    action_dim: int = 8,
    expert_width_multiplier: float = 0.75,
    num_steps: int = 10,
    chunk_size: int = 50,
    device: str = "cpu",
):
    """A lerobot `SmolVLAConfig` for our cameras/state/action on the VLM in `vlm_dir`.

    `train_expert_only` and `freeze_vision_encoder` are False so a from-scratch model trains all of
    itself (with lerobot's defaults the random VLM would stay frozen); inference does not care.
    """
    from qgf_core.lerobot_imports import lean_policies

    lean_policies()
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

    inputs = {
        f"observation.images.{cam}": PolicyFeature(type=FeatureType.VISUAL, shape=(3, sizes.image_size, sizes.image_size))
        for cam in cameras
    }
    inputs["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(state_dim,))
    return SmolVLAConfig(
        input_features=inputs,
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,))},
        vlm_model_name=str(vlm_dir),
        load_vlm_weights=False,
        resize_imgs_with_padding=(sizes.image_size, sizes.image_size),
        num_vlm_layers=sizes.text_layers,
        expert_width_multiplier=expert_width_multiplier,
        train_expert_only=False,
        freeze_vision_encoder=False,
        num_steps=num_steps,
        chunk_size=chunk_size,
        n_action_steps=chunk_size,
        device=device,
        push_to_hub=False,
    )


_VLM_DIRS: dict[VLMSizes, Path] = {}


def _vlm_dir_for(sizes: VLMSizes) -> Path:
    """One temporary VLM directory per size set and process (the tokenizer step reads it by name)."""
    if sizes not in _VLM_DIRS or not (_VLM_DIRS[sizes] / "config.json").is_file():
        _VLM_DIRS[sizes] = write_vlm_dir(Path(tempfile.mkdtemp(prefix="qgf_vlm_")) / TINY_VLM_DIRNAME, sizes)
    return _VLM_DIRS[sizes]


def make_smolvla(
    sizes: VLMSizes,
    *,
    cameras: tuple[str, ...] = ("body", "wrist"),
    state_dim: int = 8,
    action_dim: int = 8,
    expert_width_multiplier: float = 0.75,
    num_steps: int = 10,
    dataset_stats: Mapping[str, Mapping[str, Any]] | None = None,
    seed: int = 0,
    device: str = "cpu",
):
    """An untrained SmolVLA (random weights, seeded) with its lerobot pre/post processors, in memory.

    The VLM directory is written to a temporary directory (one per size set and process, kept for
    the process's life: `save_policy` copies it into the checkpoint).
    """
    import torch

    from qgf_core.lerobot_imports import lean_policies

    lean_policies()
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
    from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors

    vlm_dir = _vlm_dir_for(sizes)
    cfg = smolvla_config(
        vlm_dir, sizes, cameras=cameras, state_dim=state_dim, action_dim=action_dim,
        expert_width_multiplier=expert_width_multiplier, num_steps=num_steps, device=device,
    )
    with torch.random.fork_rng(devices=[]):  # seeded weights without disturbing the caller's RNG
        torch.manual_seed(seed)
        policy = SmolVLAPolicy(cfg)
    policy.to(device)
    preprocessor, postprocessor = make_smolvla_pre_post_processors(cfg, _clamped_stats(dataset_stats, state_dim, action_dim))
    return policy, preprocessor, postprocessor


def make_tiny_smolvla(
    *,
    image_size: int = 64,
    patch_size: int = 8,
    cameras: tuple[str, ...] = ("body", "wrist"),
    state_dim: int = 8,
    action_dim: int = 8,
    text_hidden: int = 64,
    text_layers: int = 4,
    text_heads: int = 4,
    text_kv_heads: int = 2,
    vision_hidden: int = 32,
    vision_layers: int = 2,
    vision_heads: int = 2,
    scale_factor: int = 1,
    expert_width_multiplier: float = 0.75,
    num_steps: int = 10,
    dataset_stats: Mapping[str, Mapping[str, Any]] | None = None,
    seed: int = 0,
    device: str = "cpu",
):
    """The tiny offline SmolVLA in memory: `(policy, preprocessor, postprocessor)`.

    Defaults: 64 px images, patch 8 -> 64 tokens per camera, text width 64 (so z is (128, 64) for two
    cameras), expert width 48, about 0.4 M parameters. Train it with `policy.forward(batch)` on batches
    from `preprocessor`, then `save_policy(...)`. `dataset_stats` = {"observation.state": {"mean",
    "std"}, "action": {"mean", "std"}} (std clamped to >= 1e-2); unit statistics by default.
    """
    sizes = VLMSizes(
        image_size=image_size, patch_size=patch_size, scale_factor=scale_factor, text_hidden=text_hidden,
        text_layers=text_layers, text_heads=text_heads, text_kv_heads=text_kv_heads,
        vision_hidden=vision_hidden, vision_layers=vision_layers, vision_heads=vision_heads,
    )
    if image_size % patch_size or (image_size // patch_size) % scale_factor:
        raise QGFError(
            f"image_size {image_size} must be a multiple of patch_size {patch_size} times scale_factor {scale_factor}."
        )
    return make_smolvla(
        sizes, cameras=cameras, state_dim=state_dim, action_dim=action_dim,
        expert_width_multiplier=expert_width_multiplier, num_steps=num_steps,
        dataset_stats=dataset_stats, seed=seed, device=device,
    )


def _atomic_dir_replace(tmp: Path, out: Path) -> None:
    """Move a finished checkpoint directory into place; an existing one is replaced only at the end."""
    if out.exists():
        old = out.with_name(out.name + ".old-" + os.urandom(4).hex())
        os.replace(out, old)
        os.replace(tmp, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, out)


def save_policy(policy, preprocessor, postprocessor, out_dir: str | Path) -> Path:
    """Save a SmolVLA checkpoint that loads from any directory with `load_policy`.

    Writes lerobot's `config.json`, `model.safetensors`, `policy_preprocessor*.json/.safetensors`,
    `policy_postprocessor*`, and, when the VLM is a local directory, a copy of it in `tiny_vlm/`;
    the saved VLM and tokenizer names become the relative `"tiny_vlm"`. A hub VLM id is kept as is.
    Written into a temporary sibling directory, then renamed into place.
    """
    from lerobot.processor.tokenizer_processor import TokenizerProcessorStep

    out = Path(out_dir)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        vlm_src = Path(policy.config.vlm_model_name)
        local_vlm = vlm_src.is_dir()
        if local_vlm:
            shutil.copytree(vlm_src, tmp / TINY_VLM_DIRNAME)
        tok_steps = [s for s in preprocessor.steps if isinstance(s, TokenizerProcessorStep)]
        original_vlm, original_tok = policy.config.vlm_model_name, [s.tokenizer_name for s in tok_steps]
        try:
            if local_vlm:  # relative names only in the files; restored in memory below
                policy.config.vlm_model_name = TINY_VLM_DIRNAME
                for s in tok_steps:
                    s.tokenizer_name = TINY_VLM_DIRNAME
            policy.save_pretrained(tmp)
            preprocessor.save_pretrained(tmp)
            postprocessor.save_pretrained(tmp)
        finally:
            policy.config.vlm_model_name = original_vlm
            for s, name in zip(tok_steps, original_tok):
                s.tokenizer_name = name
        _atomic_dir_replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def build_tiny_policy(out_dir: str | Path, **sizes: Any) -> Path:
    """Build the tiny offline SmolVLA (random weights) and save a complete checkpoint to `out_dir`.

    Works with HF_HUB_OFFLINE=1. `sizes` are `make_tiny_smolvla`'s keyword arguments (image_size,
    patch_size, text_hidden, ..., dataset_stats, seed); returns `out_dir`.
    """
    policy, pre, post = make_tiny_smolvla(**sizes)
    return save_policy(policy, pre, post, out_dir)
