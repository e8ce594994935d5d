"""The frozen-SmolVLA policy layer: build a tiny SmolVLA offline, load any SmolVLA, sample chunks.

Public API (imported lazily, so `import qgf_core.policy` stays free of torch and lerobot):
    build_tiny_policy(out_dir, *, image_size=64, patch_size=8, cameras=("body", "wrist"), state_dim=8,
                      action_dim=8, text_hidden=64, text_layers=4, vision_hidden=32, vision_layers=2,
                      expert_width_multiplier=0.75, dataset_stats=None, seed=0, ...) -> Path
    make_tiny_smolvla(...) -> (policy, preprocessor, postprocessor)     (same sizes, in memory)
    save_policy(policy, preprocessor, postprocessor, out_dir) -> Path
    load_policy(spec: str | Path | None, device="auto") -> FrozenPolicy
    policy_identity(path) -> {"name", "path", "fingerprint"}
    FrozenPolicy, ChunkResult, TOKEN_FORM ("connector-unscaled")
"""

_LAZY = {
    "build_tiny_policy": "qgf_core.policy.tiny",
    "make_tiny_smolvla": "qgf_core.policy.tiny",
    "make_smolvla": "qgf_core.policy.tiny",
    "save_policy": "qgf_core.policy.tiny",
    "VLMSizes": "qgf_core.policy.tiny",
    "SMOLVLA_BASE_SIZES": "qgf_core.policy.tiny",
    "DEFAULT_TASK": "qgf_core.policy.tiny",
    "load_policy": "qgf_core.policy.loading",
    "policy_identity": "qgf_core.policy.loading",
    "shipped_policy_dir": "qgf_core.policy.loading",
    "FrozenPolicy": "qgf_core.policy.frozen",
    "ChunkResult": "qgf_core.policy.frozen",
    "TOKEN_FORM": "qgf_core.policy.frozen",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'qgf_core.policy' has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(module), name)
