"""Where the recorder gets its action chunks: the `ChunkSource` protocol and the in-process policy source.

A source turns one observation into one chunk of 50 actions. `LocalPolicySource` runs the frozen
SmolVLA in this process (optionally guided by a critic); `qgf_core.serve.client.RemoteChunkSource`
asks a `qgf serve` server, so evaluation episodes can go through the served path. The recorder only
sees this protocol.

The observation is policy-keyed: `observation.images.<camera>` (uint8 H x W x 3) and
`observation.state` (float32, robot units).
"""

from __future__ import annotations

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


class LocalPolicySource:
    """The frozen policy in this process; with a critic and a guidance config, the guided sampler.

    Chunks come from `FrozenPolicy.sample_chunk`, the same call the server makes. The sampler's
    initial noise is drawn from a CPU `torch.Generator` reseeded at each episode start,
    so the same episode seed gives the same chunks (guided and unguided runs then start from the same
    noise, sample for sample).
    """

    def __init__(self, policy, critic=None, guidance=None, seed: int = 0, noise_scale: float = 1.0):
        import torch

        self.policy = policy
        self.critic = critic
        self.guidance = guidance
        self.noise_scale = float(noise_scale)  # > 1 widens the sampler's draws (exploration for critic data)
        self.generator = torch.Generator(device="cpu")
        self.generator.manual_seed(int(seed))

    def start_episode(self, seed: int | None) -> None:
        if seed is not None:
            self.generator.manual_seed(int(seed))

    def next_chunk(self, observation: dict[str, Any], task: str) -> ChunkOutput:
        out = self.policy.sample_chunk(observation, self.generator, critic=self.critic, guidance=self.guidance,
                                       task=task, noise_scale=self.noise_scale)
        return ChunkOutput(actions=out.actions, chunk=out.chunk, diagnostics=out.diagnostics)

    # ----- batched decisions (`qgf record --batch K`): K episodes, one policy call per round of decisions
    def fork(self) -> "LocalPolicySource":
        """A lane for one more episode in flight: the same policy, critic and guidance, its own noise generator."""
        return LocalPolicySource(self.policy, critic=self.critic, guidance=self.guidance, noise_scale=self.noise_scale)

    def next_chunks(self, lanes: list["LocalPolicySource"], observations: list[dict[str, Any]], task: str) -> list[ChunkOutput]:
        """One chunk per (lane, observation) in one batched call; each lane's noise comes from its own generator."""
        outs = self.policy.sample_chunks(observations, [lane.generator for lane in lanes], critic=self.critic,
                                         guidance=self.guidance, task=task, noise_scale=self.noise_scale)
        return [ChunkOutput(actions=o.actions, chunk=o.chunk, diagnostics=o.diagnostics) for o in outs]
