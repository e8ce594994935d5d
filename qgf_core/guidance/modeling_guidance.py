"""The QGF guided sampler: lerobot's SmolVLA reverse-time flow sampler with a critic-corrected velocity.

lerobot integrates x from t = 1 (noise) to t = 0 (actions) with x <- x + dt * v_t, dt = -1/num_steps,
where the model was trained on x_t = t * noise + (1 - t) * a and v = noise - a. So at every step

    a_hat     = x_t - t * v_t                   (one-step clean estimate, real action channels only)
    g         = d Q(s, z, a_hat) / d a_hat      (critic gradient; s, z from this very forward pass)
    v_guided  = v_t - m * clip(g) / beta        (m = 1 unless the disagreement gate is on)

and since dt < 0, x moves by +|dt| * m * clip(g) / beta: toward higher Q.

Installation: `GuidedVLAFlowMatching` subclasses lerobot's `VLAFlowMatching` and overrides only
`denoise_step`: the velocity, and the fan-out of the prefix key/value cache to the rows of best-of-N /
reference samples (so images, language and state go through the VLM once per observation, however
many candidates are drawn). `install(model)` assigns it to an already-loaded model's `__class__`:
no weight is copied or re-initialised. Without an active `SamplingRun` the override returns
exactly what lerobot computes. The critic lives in the `SamplingRun` (a plain object in the model's
`__dict__` only for the duration of one call), never in the module tree or the state_dict.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import torch

from qgf_core.lerobot_imports import lean_policies

lean_policies()  # SmolVLA without lerobot.policies' __init__ (every other policy's config and the factory)
from lerobot.policies.smolvla.modeling_smolvla import VLAFlowMatching  # noqa: E402
from torch import Tensor  # noqa: E402

from qgf_core.guidance.configuration_guidance import GuidanceConfig, candidates_per_observation  # noqa: E402

Critic = Callable[[Tensor, Tensor, Tensor], Tensor]
"""critic(state (B, S), tokens (B, N, D), actions (B, 50, A)) -> (B,) or (B, K)."""

_RUN_ATTR = "_qgf_run"


# ---------------------------------------------------------------------------------------------------
# Small pure functions (the algorithm, top to bottom)
# ---------------------------------------------------------------------------------------------------


def clean_action_estimate(x_t: Tensor, v_t: Tensor, t: Tensor, action_dim: int) -> Tensor:
    """a_hat = x_t - t * v_t on the real action channels: (B, chunk, action_dim)."""
    return x_t[..., :action_dim] - t.view(-1, 1, 1) * v_t[..., :action_dim]


def as_members(q: Tensor) -> Tensor:
    """Critic output as (B, K): a single member's (B,) becomes (B, 1)."""
    if q.ndim == 1:
        return q[:, None]
    if q.ndim == 2:
        return q
    raise ValueError(f"A critic must return (B,) or (B, K); got shape {tuple(q.shape)}.")


def member_std(q: Tensor) -> Tensor:
    """Population std over members (B, K) -> (B,); zero for one member."""
    return q.std(dim=1, correction=0) if q.shape[1] > 1 else torch.zeros_like(q[:, 0])


def aggregate(q: Tensor, config: GuidanceConfig) -> Tensor:
    """Combine members (B, K) into one score (B,): mean, or mean - k * std."""
    if config.ensemble_aggregation == "mean_minus_std":
        return q.mean(dim=1) - config.ensemble_std_k * member_std(q)
    return q.mean(dim=1)


def clip_per_sample(g: Tensor, max_norm: float | None) -> tuple[Tensor, Tensor, Tensor]:
    """Scale each sample's gradient (over its whole chunk) to norm <= max_norm.

    Returns (clipped g, pre-clip norm (B,), clipped-fired flag (B,)).
    """
    norm = g.flatten(1).norm(dim=1)
    if max_norm is None or not math.isfinite(max_norm):
        return g, norm, torch.zeros_like(norm, dtype=torch.bool)
    fired = norm > max_norm
    scale = torch.where(fired, max_norm / norm.clamp_min(1e-12), torch.ones_like(norm))
    return g * scale.view(-1, 1, 1), norm, fired


def gate_factor(q: Tensor, config: GuidanceConfig) -> Tensor:
    """m = max(m_min, exp(-alpha * sigma_Q)) per sample (B,); 1 when the gate is off."""
    if not config.gate:
        return torch.ones(q.shape[0], dtype=q.dtype, device=q.device)
    sigma = member_std(q)
    return torch.clamp(torch.exp(-config.gate_alpha * sigma), min=config.gate_m_min)


def step_is_guided(step: int, num_steps: int, last_k_steps: int | None) -> bool:
    """Whether Euler step `step` (0 = t 1.0, the noisiest) gets the correction."""
    return last_k_steps is None or step >= num_steps - last_k_steps


# ---------------------------------------------------------------------------------------------------
# Per-call state and diagnostics
# ---------------------------------------------------------------------------------------------------


@dataclass
class GuidanceDiagnostics:
    """What guidance did for one call, per returned chunk (batch index b).

    q_unguided: (B,) Q of plain SmolVLA's chunk from the same (first) noise sample; computed in the
        same batched pass (one extra row per observation; images encoded once) when
        `diagnose_unguided`, or free when that chunk is itself a candidate; None if not computed.
    q_guided: (B,) Q of the returned chunk; None when guidance was off (then q_unguided scores it).
    q_members: (B, K) per-member Q of the returned chunk.
    grad_norm / clipped / gate_m / correction_norm: (num_steps, B) per Euler step, for the returned
        chunk: pre-clip gradient norm (NaN on unguided steps), whether clipping fired, the gate factor
        m, and the L2 norm of the velocity correction actually applied (m * |clip(g)| / beta).
    guided_steps: which Euler steps were guided (step 0 is t = 1.0).
    best_scores / best_index: (B, N) candidate scores and (B,) winner when best-of-N ran.
    """

    guided: bool
    beta: float
    q_unguided: Tensor | None
    q_guided: Tensor | None
    q_members: Tensor | None
    grad_norm: Tensor
    clipped: Tensor
    gate_m: Tensor
    correction_norm: Tensor
    guided_steps: list[bool]
    best_scores: Tensor | None = None
    best_index: Tensor | None = None

    def chunk_record(self, row: int = 0) -> dict:
        """The one per-chunk diagnostics schema (JSON-friendly), for observation `row`.

        Both `qgf record` (qgf_guidance.json) and `qgf serve` (the chunk log and the diagnostics sent
        with each chunk) store exactly this: summary figures plus the per-flow-step series.
        """

        def first(x):
            if x is None:
                return None
            value = float(x[row])
            return value if math.isfinite(value) else None

        q_u, q_g = first(self.q_unguided), first(self.q_guided)
        grad = self.grad_norm[:, row]
        guided_grad = grad[~torch.isnan(grad)]
        return {
            "guided": bool(self.guided),
            "beta": self.beta if math.isfinite(self.beta) else "inf",
            "q_unguided": q_u,
            "q_guided": q_g,
            "delta_q": (q_g - q_u) if (q_u is not None and q_g is not None) else None,
            "q_members": self.q_members[row].tolist() if self.q_members is not None else None,
            "grad_norm_mean": float(guided_grad.mean()) if guided_grad.numel() else None,
            "clipped_steps": int(self.clipped[:, row].sum()),
            "correction_norm_mean": float(self.correction_norm[:, row].mean()),
            "best_index": int(self.best_index[row]) if self.best_index is not None else None,
            "best_scores": self.best_scores[row].tolist() if self.best_scores is not None else None,
            # per flow step (step 0 is t = 1.0); NaN gradient norms (unguided steps) become None
            "grad_norm": [None if not math.isfinite(v) else v for v in grad.tolist()],
            "clipped": [bool(v) for v in self.clipped[:, row].tolist()],
            "gate_m": self.gate_m[:, row].tolist(),
            "correction_norm": self.correction_norm[:, row].tolist(),
        }

    def to_dict(self) -> dict:
        """JSON-friendly (lists of floats; inf beta as "inf")."""

        def conv(x):
            if x is None:
                return None
            return x.detach().cpu().tolist() if isinstance(x, Tensor) else x

        return {
            "guided": self.guided,
            "beta": self.beta if math.isfinite(self.beta) else "inf",
            "q_unguided": conv(self.q_unguided),
            "q_guided": conv(self.q_guided),
            "q_members": conv(self.q_members),
            "grad_norm": conv(self.grad_norm),
            "clipped": conv(self.clipped),
            "gate_m": conv(self.gate_m),
            "correction_norm": conv(self.correction_norm),
            "guided_steps": list(self.guided_steps),
            "best_scores": conv(self.best_scores),
            "best_index": conv(self.best_index),
        }


@dataclass
class SamplingRun:
    """State of one sampling call, held by the model only while the call runs.

    rows: (R,) observation index of each sampled row (None: one row per observation, lerobot as is).
    guide_rows: (R,) True where the velocity is corrected (False rows are plain SmolVLA samples).
    """

    action_dim: int
    num_steps: int
    rows: Tensor | None = None
    critic: Critic | None = None
    config: GuidanceConfig | None = None
    state: Tensor | None = None  # (B, S) normalized state of the observations
    guide_rows: Tensor | None = None
    captured: list[Tensor] = field(default_factory=list)  # connector outputs, one per camera
    step: int = 0
    grad_norm: list[Tensor] = field(default_factory=list)
    clipped: list[Tensor] = field(default_factory=list)
    gate_m: list[Tensor] = field(default_factory=list)
    correction_norm: list[Tensor] = field(default_factory=list)
    guided_steps: list[bool] = field(default_factory=list)
    cache_fanned_out: bool = False  # the prefix KV cache was expanded from observations to rows

    def tokens(self) -> Tensor:
        """z (B, N, D) of the observations: connector outputs concatenated over cameras."""
        if not self.captured:
            raise RuntimeError("No visual tokens were captured: the image encoder did not run.")
        return torch.cat(self.captured, dim=1)

    def by_row(self, x: Tensor) -> Tensor:
        return x if self.rows is None else x.index_select(0, self.rows)

    def guide(self, x_t: Tensor, v_t: Tensor, t: Tensor) -> Tensor:
        """The QGF velocity for one Euler step (records the step's diagnostics)."""
        cfg, step = self.config, self.step
        self.step += 1
        n_rows = v_t.shape[0]
        active = step_is_guided(step, self.num_steps, cfg.last_k_steps)
        self.guided_steps.append(active)
        if not active:
            nan = torch.full((n_rows,), float("nan"), device=v_t.device)
            self.grad_norm.append(nan)
            self.clipped.append(torch.zeros(n_rows, dtype=torch.bool, device=v_t.device))
            self.gate_m.append(torch.ones(n_rows, device=v_t.device))
            self.correction_norm.append(torch.zeros(n_rows, device=v_t.device))
            return v_t

        # The critic runs on the guided rows only (unguided reference rows need no gradient).
        guided = self.guide_rows.nonzero()[:, 0]
        obs = guided if self.rows is None else self.rows.index_select(0, guided)
        state, tokens = self.state.index_select(0, obs), self.tokens().index_select(0, obs)
        x_g, v_g, t_g = x_t.index_select(0, guided), v_t.index_select(0, guided), t.index_select(0, guided)
        with torch.enable_grad():  # lerobot samples under no_grad; the gradient is wrt a_hat only
            a_hat = clean_action_estimate(x_g, v_g, t_g, self.action_dim).detach().requires_grad_(True)
            q = as_members(self.critic(state, tokens, a_hat)).float()
            (g,) = torch.autograd.grad(aggregate(q, cfg).sum(), a_hat)
        g, norm, fired = clip_per_sample(g.detach(), cfg.clip_norm)
        m = gate_factor(q.detach(), cfg)
        correction = m.view(-1, 1, 1) * g / cfg.beta

        def full(values: Tensor, fill) -> Tensor:  # per guided row -> per row
            out = torch.full((n_rows, *values.shape[1:]), fill, dtype=values.dtype, device=values.device)
            return out.index_copy(0, guided, values)

        self.grad_norm.append(full(norm, float("nan")))
        self.clipped.append(full(fired, False))
        self.gate_m.append(full(m, 1.0))
        self.correction_norm.append(full(correction.flatten(1).norm(dim=1), 0.0))
        v = v_t.clone()
        v[guided, :, : self.action_dim] = v_g[..., : self.action_dim] - correction.to(v_t.dtype)
        return v


class GuidedVLAFlowMatching(VLAFlowMatching):
    """lerobot's VLAFlowMatching with the QGF velocity; identical to it when no run is active."""

    def denoise_step(self, prefix_pad_masks, past_key_values, x_t, timestep):
        run = self.__dict__.get(_RUN_ATTR)
        if run is not None and run.rows is not None and prefix_pad_masks.shape[0] != x_t.shape[0]:
            # The prefix (images, language, state) went through the VLM once per observation; the
            # extra rows (best-of-N candidates, the unguided reference) share its key/value cache,
            # fanned out once here (denoise steps only crop the cache, never re-batch it).
            if not run.cache_fanned_out:
                past_key_values.batch_select_indices(run.rows)
                run.cache_fanned_out = True
            prefix_pad_masks = prefix_pad_masks.index_select(0, run.rows)
        v_t = super().denoise_step(prefix_pad_masks, past_key_values, x_t, timestep)
        if run is None or run.critic is None or not run.config.corrects_velocity:
            return v_t
        return run.guide(x_t, v_t, timestep)


def install(model: VLAFlowMatching) -> VLAFlowMatching:
    """Make a loaded lerobot VLAFlowMatching guidable in place (class swap; weights untouched)."""
    if not isinstance(model, GuidedVLAFlowMatching):
        if type(model) is not VLAFlowMatching:
            raise TypeError(f"Expected lerobot's VLAFlowMatching, got {type(model).__name__}.")
        model.__class__ = GuidedVLAFlowMatching
    return model


class active_run:
    """Context manager: attach a SamplingRun to the model for one call, always detach afterwards."""

    def __init__(self, model: VLAFlowMatching, run: SamplingRun):
        self.model, self.run = model, run

    def __enter__(self) -> SamplingRun:
        # A plain object in __dict__ (not an nn.Module attribute): never a submodule, never saved.
        object.__setattr__(self.model, _RUN_ATTR, self.run)
        return self.run

    def __exit__(self, *exc) -> None:
        self.model.__dict__.pop(_RUN_ATTR, None)


def score(critic: Critic, state: Tensor, tokens: Tensor, actions: Tensor) -> Tensor:
    """Critic members (B, K) for final chunks, without gradient."""
    with torch.no_grad():
        return as_members(critic(state, tokens, actions)).float()


# ---------------------------------------------------------------------------------------------------
# One guided sampling call
# ---------------------------------------------------------------------------------------------------


@dataclass
class SampleOutput:
    chunk: Tensor  # (B, chunk, action_dim) normalized, the returned chunk per observation
    tokens: Tensor  # (B, N, D) visual tokens captured from this forward pass
    noise: Tensor  # (B, chunk, max_action_dim) the noise of the returned chunk
    diagnostics: GuidanceDiagnostics | None


class _eval_mode:
    """Run a critic nn.Module in eval mode (no dropout) for the call, restoring its mode after."""

    def __init__(self, critic):
        self.critic = critic
        self.was_training = bool(getattr(critic, "training", False))

    def __enter__(self):
        if self.was_training:
            self.critic.eval()

    def __exit__(self, *exc):
        if self.was_training:
            self.critic.train()


def _connector(policy):
    return policy.model.vlm_with_expert.get_vlm_model().connector


def guided_sample(
    policy,
    batch: dict,
    noise: Tensor,
    state: Tensor,
    *,
    critic: Critic | None = None,
    config: GuidanceConfig | None = None,
) -> SampleOutput:
    """Sample chunks from a (guidance-installed) SmolVLAPolicy, guided by `critic` per `config`.

    batch: a preprocessed lerobot batch of B observations; state: its normalized state (B, S).
    noise: (B * N, chunk, max_action_dim), rows ordered observation-major (row b * N + j is candidate
    j of observation b), N = config.best_of_n when best-of-N runs, else 1.
    With no critic, no config, or `config.enabled` False the output is exactly
    `policy.predict_action_chunk(batch, noise=noise)` (the critic, if given, only scores it).
    """
    model = install(policy.model)
    action_dim = policy.config.action_feature.shape[0]
    num_steps = policy.config.num_steps
    n_obs = state.shape[0]
    use_guidance = critic is not None and config is not None and config.enabled
    n_cand = candidates_per_observation(config, critic is not None)
    if noise.shape[0] != n_obs * n_cand:
        raise ValueError(f"noise has {noise.shape[0]} rows; expected {n_obs} observations x {n_cand} candidates.")
    corrects = use_guidance and config.corrects_velocity and (n_cand == 1 or config.best_of_n_guided)
    # An unguided reference row per observation (noise of candidate 0) only when no candidate is already one.
    reference = corrects and config.diagnose_unguided

    obs_index = torch.arange(n_obs, device=noise.device)
    rows = obs_index.repeat_interleave(n_cand)
    guide_rows = torch.full((rows.shape[0],), corrects, dtype=torch.bool, device=noise.device)
    noise_rows = noise
    if reference:
        rows = torch.cat([rows, obs_index])
        guide_rows = torch.cat([guide_rows, torch.zeros(n_obs, dtype=torch.bool, device=noise.device)])
        noise_rows = torch.cat([noise, noise[::n_cand]])
    run = SamplingRun(
        action_dim=action_dim,
        num_steps=num_steps,
        rows=None if rows.shape[0] == n_obs else rows,
        critic=critic if corrects else None,
        config=config if corrects else None,
        state=state,
        guide_rows=guide_rows,
    )
    hook = _connector(policy).register_forward_hook(lambda _m, _i, out: run.captured.append(out.detach()))
    try:
        with active_run(model, run), _eval_mode(critic):
            actions = policy.predict_action_chunk(batch, noise=noise_rows)
    finally:
        hook.remove()
    tokens = run.tokens()
    if critic is None or config is None:
        return SampleOutput(actions, tokens, noise, None)

    # Score the final chunks of every row, pick the best-of-N winner.
    with _eval_mode(critic):
        q_rows = score(critic, run.by_row(state), run.by_row(tokens), actions)
    cand = q_rows[: n_obs * n_cand]
    cand_scores = aggregate(cand, config).view(n_obs, n_cand)
    best = cand_scores.argmax(dim=1) if n_cand > 1 else torch.zeros(n_obs, dtype=torch.long, device=noise.device)
    win = obs_index * n_cand + best
    chunk = actions.index_select(0, win)

    def per_step(values: list[Tensor], fill: float | bool) -> Tensor:
        if not values:
            dtype = torch.bool if isinstance(fill, bool) else torch.float32
            return torch.full((num_steps, n_obs), fill, dtype=dtype)
        return torch.stack(values).index_select(1, win).cpu()

    if reference:
        q_unguided = aggregate(q_rows[n_obs * n_cand :], config)
    elif not corrects:  # the plain-SmolVLA chunk of the first noise sample is candidate 0
        q_unguided = cand_scores[:, 0]
    else:
        q_unguided = None
    applied = corrects or n_cand > 1
    diagnostics = GuidanceDiagnostics(
        guided=corrects,
        beta=float(config.beta) if corrects else float("inf"),
        q_unguided=None if q_unguided is None else q_unguided.cpu(),
        q_guided=cand_scores.gather(1, best[:, None])[:, 0].cpu() if applied else None,
        q_members=cand.index_select(0, win).cpu(),
        grad_norm=per_step(run.grad_norm, float("nan")),
        clipped=per_step(run.clipped, False),
        gate_m=per_step(run.gate_m, 1.0),
        correction_norm=per_step(run.correction_norm, 0.0),
        guided_steps=run.guided_steps or [False] * num_steps,
        best_scores=cand_scores.cpu() if n_cand > 1 else None,
        best_index=best.cpu() if n_cand > 1 else None,
    )
    return SampleOutput(chunk, tokens, noise.index_select(0, win), diagnostics)
