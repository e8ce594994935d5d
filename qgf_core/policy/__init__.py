"""The frozen-SmolVLA policy layer: build a tiny SmolVLA offline, load any SmolVLA, sample chunks.

Import the module that defines what you use (the package itself is empty, so `import qgf_core.policy`
stays free of torch and lerobot, and the layer contract sees every import):
    qgf_core.policy.tiny      build_tiny_policy(out_dir, *, image_size=64, ...) -> Path, make_tiny_smolvla(...),
                              make_smolvla, save_policy(policy, preprocessor, postprocessor, out_dir) -> Path
    qgf_core.policy.loading   load_policy(spec, device="auto") -> FrozenPolicy, policy_identity(path),
                              shipped_policy_dir(), resolve_policy(...), fingerprint(path)
    qgf_core.policy.frozen    FrozenPolicy, ChunkResult, TOKEN_FORM ("connector-unscaled")
"""
