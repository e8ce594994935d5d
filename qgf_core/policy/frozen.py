"""`FrozenPolicy`: a loaded SmolVLA that is never trained, with chunks, visual tokens and guidance.

Everything goes through lerobot's own code: the preprocessor (rename, batch, tokenizer, device,
normalizer), `SmolVLAPolicy.predict_action_chunk` (the pinned sampler) and the postprocessor
(unnormalizer). The visual tokens z of an observation are caught by a forward hook on the VLM's
connector during that same pass, so they cost nothing extra.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch
from torch import Tensor

from qgf_core.errors import QGFError
from qgf_core.guidance.configuration_guidance import GuidanceConfig, candidates_per_observation
from qgf_core.guidance.modeling_guidance import Critic, GuidanceDiagnostics, guided_sample, install
from qgf_core.policy.tiny import DEFAULT_TASK

TOKEN_FORM = "connector-unscaled"
"""z = per camera embed_image output (vision encoder + connector), before embed_prefix's sqrt(D) scale."""

STATE_KEY = "observation.state"
ACTION_KEY = "action"


@dataclass
class ChunkResult:
    """One call of `FrozenPolicy.predict_chunk`.

    chunk: (B, 50, action_dim) normalized action chunk (the sampler's output, real channels only).
    state: (B, S) normalized state the policy saw.
    tokens: (B, N, D) visual tokens z (token form "connector-unscaled") from the same forward pass.
    noise: (B, 50, max_action_dim) the noise that produced the returned chunk.
    diagnostics: GuidanceDiagnostics when a critic was given, else None.
    """

    chunk: Tensor
    state: Tensor
    tokens: Tensor
    noise: Tensor
    diagnostics: GuidanceDiagnostics | None


@dataclass
class SampledChunk:
    """One chunk for one observation, as the recorder executes it and the server returns it.

    actions: (50, A) float32 in robot units (what is executed); chunk: (50, A) float32 normalized
    (what is stored and later aligned); diagnostics: `GuidanceDiagnostics.chunk_record()` (the one
    schema) when a critic was given, else None; timing: milliseconds of each stage.
    """

    actions: np.ndarray
    chunk: np.ndarray
    diagnostics: dict | None
    timing: dict


def _sync(device) -> None:
    if str(device).startswith("cuda"):
        torch.cuda.synchronize()


def _find_step(pipeline, cls_name: str):
    for step in pipeline.steps:
        if type(step).__name__ == cls_name:
            return step
    raise QGFError(f"The policy's processor has no {cls_name}; re-save the checkpoint with qgf or lerobot 0.6.")


class FrozenPolicy:
    """A frozen lerobot SmolVLA plus its processors.

    Attributes: policy (SmolVLAPolicy in eval mode, every parameter requires_grad False),
    preprocessor, postprocessor, identity ({"name", "path", "fingerprint"}), camera_keys (in
    config.image_features order), state_dim, action_dim, chunk_size, max_action_dim, num_steps,
    token_shape (N, D), token_form ("connector-unscaled"), device, task (default instruction).
    """

    token_form = TOKEN_FORM

    def __init__(self, policy, preprocessor, postprocessor, identity: dict | None = None, device: str = "cpu"):
        self.policy = policy.to(device)
        self.policy.eval()
        for p in self.policy.parameters():
            p.requires_grad_(False)
        install(self.policy.model)
        self.preprocessor = preprocessor
        self.postprocessor = postprocessor
        self.identity = identity or {"name": None, "path": None, "fingerprint": None}
        self.device = device
        cfg = self.policy.config
        self.camera_keys: list[str] = list(cfg.image_features)
        self.state_dim: int = cfg.robot_state_feature.shape[0]
        self.action_dim: int = cfg.action_feature.shape[0]
        self.chunk_size: int = cfg.chunk_size
        self.max_action_dim: int = cfg.max_action_dim
        self.num_steps: int = cfg.num_steps
        self.task = DEFAULT_TASK
        self._normalizer = _find_step(preprocessor, "NormalizerProcessorStep")
        self.token_shape: tuple[int, int] = self._token_shape()

    # ------------------------------------------------------------------ observations -> batch

    def _token_shape(self) -> tuple[int, int]:
        vlm = self.policy.model.vlm_with_expert.config
        v = vlm.vision_config
        per_cam = (v.image_size // v.patch_size) ** 2 // vlm.scale_factor**2
        return per_cam * (len(self.camera_keys) + self.policy.config.empty_cameras), vlm.text_config.hidden_size

    def batch_from_observations(self, observations: dict | Sequence[dict], task: str | None = None) -> dict:
        """Raw observations -> a preprocessed, normalized lerobot batch on the policy's device.

        Each observation: {"observation.images.<cam>": uint8 (H, W, 3) array per camera in
        camera_keys, "observation.state": (state_dim,) float array in robot units}. Images become
        float [0, 1] (3, H, W) as lerobot's processors expect; `task` defaults to the bottle task.
        """
        obs_list = [observations] if isinstance(observations, dict) else list(observations)
        if not obs_list:
            raise QGFError("No observations were given to the policy; pass at least one observation dict.")
        raw: dict[str, Any] = {}
        for key in self.camera_keys:
            frames = []
            for i, obs in enumerate(obs_list):
                if key not in obs:
                    raise QGFError(f"Observation {i} has no {key!r}; the policy needs cameras {self.camera_keys}.")
                img = np.asarray(obs[key])
                if img.dtype != np.uint8 or img.ndim != 3 or img.shape[-1] != 3:
                    raise QGFError(
                        f"Observation {i} field {key!r} must be a uint8 HxWx3 image; got {img.dtype} {img.shape}."
                    )
                frames.append(torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1))
            raw[key] = torch.stack(frames).float().div_(255.0)
        states = []
        for i, obs in enumerate(obs_list):
            if STATE_KEY not in obs:
                raise QGFError(f"Observation {i} has no {STATE_KEY!r}; add the robot state ({self.state_dim} values).")
            s = np.asarray(obs[STATE_KEY], dtype=np.float32).reshape(-1)
            if s.shape[0] != self.state_dim:
                raise QGFError(
                    f"Observation {i} field {STATE_KEY!r} has {s.shape[0]} values; the policy expects {self.state_dim}."
                )
            states.append(torch.from_numpy(s))
        raw[STATE_KEY] = torch.stack(states)
        raw["task"] = [task or self.task] * len(obs_list)
        return self.preprocessor(raw)

    # ------------------------------------------------------------------ sampling

    def make_noise(self, batch_size: int, generator: torch.Generator | None = None) -> Tensor:
        """Standard-normal noise (batch_size, chunk_size, max_action_dim), as lerobot samples it."""
        shape = (batch_size, self.chunk_size, self.max_action_dim)
        return torch.randn(shape, generator=generator, dtype=torch.float32).to(self.device)

    def _prepare_noise(self, noise: Tensor | None, rows: int, generator) -> Tensor:
        if noise is None:
            return self.make_noise(rows, generator)
        noise = torch.as_tensor(noise, dtype=torch.float32)
        if noise.ndim == 4:  # (B, N, chunk, dim) -> observation-major rows
            noise = noise.reshape(-1, *noise.shape[2:])
        if noise.ndim != 3 or noise.shape[0] != rows or noise.shape[1] != self.chunk_size:
            raise ValueError(f"noise must be ({rows}, {self.chunk_size}, {self.max_action_dim}); got {tuple(noise.shape)}.")
        if noise.shape[2] == self.action_dim < self.max_action_dim:
            # Padding channels are ignored on output; zero-filled here so the same noise gives the same chunk.
            noise = torch.nn.functional.pad(noise, (0, self.max_action_dim - self.action_dim))
        elif noise.shape[2] != self.max_action_dim:
            raise ValueError(f"noise last dim must be {self.max_action_dim} (or {self.action_dim}); got {noise.shape[2]}.")
        return noise.to(self.device)

    def batch_state(self, batch: dict) -> Tensor:
        """The normalized state (B, S) of a preprocessed batch."""
        s = batch[STATE_KEY]
        return s[:, -1] if s.ndim > 2 else s

    def predict_chunk(
        self,
        batch: dict,
        noise: Tensor | None = None,
        guidance: GuidanceConfig | None = None,
        critic: Critic | None = None,
        generator: torch.Generator | None = None,
    ) -> ChunkResult:
        """Sample one normalized chunk per observation, optionally guided by `critic`.

        batch: from `batch_from_observations` (or lerobot's preprocessor).
        noise: (B, 50, max_action_dim=32) as lerobot expects, or (B, 50, action_dim) (zero-padded
            here); with best-of-N, (B * N, 50, .) observation-major or (B, N, 50, .). None: drawn
            from `generator` (or torch's global RNG).
        guidance / critic: both needed to guide (critic(state, tokens, actions) -> (B,) or (B, K));
            the critic alone scores the unguided chunk in `diagnostics`.
        """
        state = self.batch_state(batch)
        n_cand = candidates_per_observation(guidance, critic is not None)
        noise = self._prepare_noise(noise, state.shape[0] * n_cand, generator)
        out = guided_sample(self.policy, batch, noise, state, critic=critic, config=guidance)
        return ChunkResult(out.chunk, state, out.tokens, out.noise, out.diagnostics)

    def sample_chunk(
        self,
        observation: dict,
        generator: torch.Generator | None = None,
        *,
        critic: Critic | None = None,
        guidance: GuidanceConfig | None = None,
        task: str | None = None,
        noise_scale: float = 1.0,
    ) -> SampledChunk:
        """The one way qgf turns an observation into an executed chunk (recorder, server, plugins).

        observation: {"observation.images.<cam>": uint8 HxWx3, "observation.state": (S,) robot units}.
        generator: a CPU generator for the initial noise (CPU and GPU runs of a seed share noise);
            None uses torch's global RNG.
        critic / guidance: as in `predict_chunk` (best-of-N draws its N candidates here).
        noise_scale: multiplies the initial noise (1.0: the stock sampler; > 1 widens the draws, an
            exploration option for critic data, recorded as its own condition).
        """
        return self.sample_chunks([observation], [generator], critic=critic, guidance=guidance, task=task,
                                  noise_scale=noise_scale)[0]

    def sample_chunks(
        self,
        observations: Sequence[dict],
        generators: Sequence[torch.Generator | None],
        *,
        critic: Critic | None = None,
        guidance: GuidanceConfig | None = None,
        task: str | None = None,
        noise_scale: float = 1.0,
    ) -> list[SampledChunk]:
        """`sample_chunk` for several observations in one batched policy call (`qgf record --batch`).

        Observation b's initial noise comes from generators[b] alone, drawn exactly as `sample_chunk`
        draws it, so which other observations share the batch changes no episode's noise (the chunks
        then agree with one-at-a-time sampling up to float rounding of batched matrix products).
        """
        if len(observations) != len(generators):
            raise ValueError(f"{len(observations)} observations but {len(generators)} generators; pass one generator per observation.")
        t0 = time.perf_counter()
        batch = self.batch_from_observations(list(observations), task)
        n_cand = candidates_per_observation(guidance, critic is not None)
        noise = torch.cat([self.make_noise(n_cand, generator=g) for g in generators])
        if noise_scale != 1.0:
            noise = noise * float(noise_scale)
        _sync(self.device)
        t1 = time.perf_counter()
        result = self.predict_chunk(batch, noise=noise, guidance=guidance, critic=critic)
        _sync(self.device)
        t2 = time.perf_counter()
        actions = self.unnormalize_actions(result.chunk).detach().float().cpu().numpy().astype(np.float32)
        chunks = result.chunk.detach().float().cpu().numpy().astype(np.float32)
        records = [result.diagnostics.chunk_record(b) if result.diagnostics is not None else None for b in range(len(chunks))]
        t3 = time.perf_counter()
        timing = {"preprocess_ms": 1000 * (t1 - t0), "sample_ms": 1000 * (t2 - t1), "postprocess_ms": 1000 * (t3 - t2),
                  "total_ms": 1000 * (t3 - t0), "batch": len(chunks)}
        return [SampledChunk(actions=actions[b], chunk=chunks[b], diagnostics=records[b], timing=dict(timing)) for b in range(len(chunks))]

    @torch.no_grad()
    def visual_tokens(self, batch: dict) -> Tensor:
        """z (B, N, D) for a preprocessed batch, without sampling: lerobot's prepare_images, then the
        same `embed_image` (vision encoder + connector) per camera that the sampler calls."""
        images, _ = self.policy.prepare_images(batch)
        embed = self.policy.model.vlm_with_expert.embed_image
        return torch.cat([embed(img) for img in images], dim=1)

    # ------------------------------------------------------------------ statistics

    def _stats(self, key: str, like: Tensor) -> tuple[Tensor, Tensor]:
        stats = self._normalizer._tensor_stats.get(key)
        if not stats or "mean" not in stats:
            raise QGFError(f"The policy's preprocessor holds no mean/std for {key!r}; the checkpoint is incomplete.")
        return stats["mean"].to(like), stats["std"].to(like)

    def normalize_state(self, state) -> Tensor:
        """Robot-unit state (..., S) -> normalized, with the policy's own statistics (same formula as lerobot)."""
        x = torch.as_tensor(np.asarray(state) if not isinstance(state, Tensor) else state, dtype=torch.float32)
        mean, std = self._stats(STATE_KEY, x)
        return (x - mean) / (std + self._normalizer.eps)

    def normalize_actions(self, actions) -> Tensor:
        """Robot-unit actions (..., A) -> normalized, with the policy's own statistics."""
        x = torch.as_tensor(np.asarray(actions) if not isinstance(actions, Tensor) else actions, dtype=torch.float32)
        mean, std = self._stats(ACTION_KEY, x)
        return (x - mean) / (std + self._normalizer.eps)

    def unnormalize_actions(self, chunk: Tensor) -> Tensor:
        """Normalized chunk (B, 50, A) -> robot units on CPU, through the policy's postprocessor."""
        return self.postprocessor(torch.as_tensor(chunk, dtype=torch.float32))

    def __repr__(self) -> str:
        return (
            f"FrozenPolicy(name={self.identity.get('name')!r}, cameras={self.camera_keys}, state_dim={self.state_dim}, "
            f"action_dim={self.action_dim}, chunk_size={self.chunk_size}, token_shape={self.token_shape}, device={self.device!r})"
        )
