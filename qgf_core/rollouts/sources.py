"""Where the recorder gets its action chunks: the `ChunkSource` protocol and the in-process policy source.

A source turns one observation into one chunk of 50 actions. `LocalPolicySource` runs the frozen
SmolVLA in this process (optionally guided by a critic); `qgf_core.serve.client.RemoteChunkSource`
asks a `qgf serve` server, so evaluation episodes can go through the served path. The recorder only
sees this protocol.

The observation is policy-keyed: `observation.images.<camera>` (uint8 H x W x 3) and
`observation.state` (float32, robot units).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np


@dataclass
class ChunkOutput:
    """One chunk from the policy, in both spaces the recorder needs."""

    actions: np.ndarray  # (50, A) float32 actions in robot units (what is executed)
    chunk: np.ndarray  # (50, A) float32 the sampler's normalized chunk (what is stored and later aligned)
    diagnostics: dict[str, Any] | None = None  # guidance diagnostics (q_unguided, q_guided, ...), None when unguided


@runtime_checkable
class ChunkSource(Protocol):
    """Anything that turns an observation into a chunk.

    `start_episode(seed)` is called before each episode's first chunk (sources that draw randomness
    reseed there so a run is reproducible; others may do nothing).
    """

    def start_episode(self, seed: int | None) -> None: ...

    def next_chunk(self, observation: dict[str, Any], task: str) -> ChunkOutput: ...


def _to_numpy(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().float().cpu().numpy()
    return np.asarray(x, dtype=np.float32)


def _plain(value: Any) -> Any:
    """Diagnostics as JSON-friendly values (tensors and arrays become floats or lists)."""
    if hasattr(value, "to_dict"):
        return _plain(value.to_dict())
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        value = {f.name: getattr(value, f.name) for f in dataclasses.fields(value)}
    if hasattr(value, "detach"):
        value = value.detach().float().cpu().numpy()
    if isinstance(value, np.ndarray):
        value = value.reshape(-1)[0].item() if value.size == 1 else value.tolist()
    elif isinstance(value, np.generic):
        value = value.item()
    elif isinstance(value, dict):
        value = {str(k): _plain(v) for k, v in value.items()}
    elif isinstance(value, (list, tuple)):
        value = [_plain(v) for v in value]
    return value


class LocalPolicySource:
    """The frozen policy in this process; with a critic and a guidance config, the guided sampler.

    The sampler's initial noise is drawn from a CPU `torch.Generator` reseeded at each episode start,
    so the same episode seed gives the same chunks (guided and unguided runs then start from the same
    noise, sample for sample).
    """

    def __init__(self, policy, critic=None, guidance=None, seed: int = 0):
        import torch

        self.policy = policy
        self.critic = critic
        self.guidance = guidance
        self.generator = torch.Generator(device="cpu")
        self.generator.manual_seed(int(seed))

    def start_episode(self, seed: int | None) -> None:
        if seed is not None:
            self.generator.manual_seed(int(seed))

    def next_chunk(self, observation: dict[str, Any], task: str) -> ChunkOutput:
        batch = self.policy.batch_from_observations(observation, task)
        rows = self.guidance.best_of_n if (self.guidance is not None and self.critic is not None and self.guidance.selects) else 1
        # Drawn on the CPU generator, then moved: CPU and GPU runs of a seed share the same noise.
        noise = self.policy.make_noise(rows, generator=self.generator)
        result = self.policy.predict_chunk(batch, noise=noise, guidance=self.guidance, critic=self.critic)
        actions = self.policy.unnormalize_actions(result.chunk)
        diagnostics = _plain(result.diagnostics) if result.diagnostics else None
        return ChunkOutput(actions=_to_numpy(actions)[0], chunk=_to_numpy(result.chunk)[0], diagnostics=diagnostics)
