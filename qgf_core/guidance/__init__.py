"""The QGF guided sampler: a critic's gradient corrects the frozen SmolVLA's flow velocity.

`configuration_guidance.GuidanceConfig` is cheap to import. The sampler itself
(`modeling_guidance`: `guided_sample`, `GuidedVLAFlowMatching`, `GuidanceDiagnostics`) imports
torch and lerobot; import it where it is used.
"""
