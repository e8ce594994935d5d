"""The QGF guided sampler: a critic's gradient corrects the frozen SmolVLA's flow velocity.

`GuidanceConfig` (configuration_guidance) is cheap to import. The sampler itself
(`modeling_guidance`: `guided_sample`, `GuidedVLAFlowMatching`, `GuidanceDiagnostics`) imports
torch and lerobot, so it is loaded on first attribute access only.
"""

from qgf_core.guidance.configuration_guidance import GuidanceConfig

_LAZY = {"guided_sample", "GuidedVLAFlowMatching", "GuidanceDiagnostics", "SampleOutput", "install", "clip_per_sample"}

__all__ = ["GuidanceConfig", *sorted(_LAZY)]


def __getattr__(name: str):
    if name in _LAZY:
        from qgf_core.guidance import modeling_guidance

        return getattr(modeling_guidance, name)
    raise AttributeError(f"module 'qgf_core.guidance' has no attribute {name!r}")
