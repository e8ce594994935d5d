"""Torch device selection ("auto" -> cuda, then mps, then cpu)."""

from __future__ import annotations

from qgf_core.errors import QGFError


def resolve_device(spec: str | None = "auto") -> str:
    import torch

    spec = (spec or "auto").lower()
    if spec == "auto":
        if torch.cuda.is_available():
            return "cuda"
        if getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available():
            return "mps"
        return "cpu"
    if spec.startswith("cuda") and not torch.cuda.is_available():
        raise QGFError(f"Device {spec!r} was requested but torch sees no CUDA device; use --device cpu.")
    if spec == "mps" and not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
        raise QGFError("Device 'mps' was requested but is not available on this machine; use --device cpu.")
    if not (spec == "cpu" or spec == "mps" or spec.startswith("cuda")):
        raise QGFError(f"Unknown device {spec!r}; use auto, cpu, cuda, cuda:N or mps.")
    return spec
