"""Implicit Q-Learning on action chunks, as the paper states it, in small pure functions.

One step, for a batch of transitions (s, z, a, r, d, s', z'):

    1. value:  delta = Qbar(s, z, a) - V(s, z)          (Qbar: the slowly updated *target* critic)
               L_V   = E[w(delta) delta^2],  w = expectile if delta > 0 else 1 - expectile
    2. critic: y     = r + discount (1 - d) V(s', z')   (V *after* step 1 of this same step)
               L_Q   = E[(Q(s, z, a) - y)^2]
    3. target: Qbar <- (1 - polyak) Qbar + polyak Q

Two known reimplementation bugs are avoided on purpose: V's regression target comes from the target
critic, not the online one; and Q's TD target is computed from the current V (just updated, in this
step), never from a cached or earlier copy of V. Targets are computed without dropout (V in eval mode
for V(s', z'); the target critic always in eval mode) so the regression targets are not noisy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from qgf_core.critic.configuration_critic import IQLConfig


def expectile_loss(diff: Tensor, expectile: float) -> Tensor:
    """E[w(diff) diff^2] with w = expectile where diff > 0, else 1 - expectile (diff = Qbar - V)."""
    weight = torch.where(diff > 0, torch.full_like(diff, expectile), torch.full_like(diff, 1.0 - expectile))
    return (weight * diff.pow(2)).mean()


def scheduled_lr(base: float, step: int, total_steps: int, schedule: str) -> float:
    """Learning rate for optimizer step `step` (0-based) of `total_steps`: constant, or cosine-annealed to 0."""
    if schedule == "constant":
        return base
    return 0.5 * base * (1.0 + math.cos(math.pi * min(step, total_steps) / max(total_steps, 1)))


def td_target(reward: Tensor, terminal: Tensor, next_v: Tensor, discount: float) -> Tensor:
    """y = r + discount (1 - d) V(s', z'); a terminal chunk's target is its reward alone."""
    return reward + discount * (1.0 - terminal) * next_v


@torch.no_grad()
def soft_update(target: nn.Module, online: nn.Module, polyak: float) -> None:
    """Polyak averaging, in place: target <- (1 - polyak) target + polyak online."""
    for t, o in zip(target.parameters(), online.parameters(), strict=True):
        t.mul_(1.0 - polyak).add_(o.detach(), alpha=polyak)


@dataclass
class IQLMember:
    """One independently seeded IQL learner: online critic, target critic, value model, optimizers.

    `q` and `v` may be wrapped by accelerate (DDP); `q_target` never is (it is not trained by gradients).
    """

    q: nn.Module
    q_target: nn.Module
    v: nn.Module
    q_opt: torch.optim.Optimizer
    v_opt: torch.optim.Optimizer
    accelerator: object | None = field(default=None, repr=False)

    def backward(self, loss: Tensor) -> None:
        if self.accelerator is not None:
            self.accelerator.backward(loss)
        else:
            loss.backward()

    def online_q(self) -> nn.Module:
        """The online critic without any DDP wrapper (for the Polyak update and for saving)."""
        return self.accelerator.unwrap_model(self.q) if self.accelerator is not None else self.q

    def online_v(self) -> nn.Module:
        return self.accelerator.unwrap_model(self.v) if self.accelerator is not None else self.v


def _optimize(member: IQLMember, optimizer: torch.optim.Optimizer, module: nn.Module, loss: Tensor, grad_clip: float) -> Tensor:
    optimizer.zero_grad(set_to_none=True)
    member.backward(loss)
    grad_norm = torch.nn.utils.clip_grad_norm_(module.parameters(), grad_clip)
    optimizer.step()
    return grad_norm


@torch.no_grad()
def next_value(v: nn.Module, next_state: Tensor, next_tokens: Tensor) -> Tensor:
    """V(s', z') without dropout (the model is put back in its previous mode)."""
    was_training = v.training
    v.eval()
    value = v(next_state, next_tokens)
    v.train(was_training)
    return value


def iql_step(member: IQLMember, batch: dict[str, Tensor], config: IQLConfig) -> dict[str, float]:
    """One IQL update of `member` on `batch` (keys: state, tokens, actions, reward, terminal, next_state, next_tokens)."""
    s, z, a = batch["state"], batch["tokens"], batch["actions"]
    r, d = batch["reward"], batch["terminal"]

    # 1. Value: expectile regression of V(s, z) toward the target critic.
    with torch.no_grad():
        q_bar = member.q_target(s, z, a)
    v = member.v(s, z)
    v_loss = expectile_loss(q_bar - v, config.expectile)
    v_grad = _optimize(member, member.v_opt, member.v, v_loss, config.grad_clip)

    # 2. Critic: TD regression toward r + discount (1 - d) V(s', z') with the V just updated.
    y = td_target(r, d, next_value(member.v, batch["next_state"], batch["next_tokens"]), config.discount)
    q = member.q(s, z, a)
    q_loss = (q - y).pow(2).mean()
    q_grad = _optimize(member, member.q_opt, member.q, q_loss, config.grad_clip)

    # 3. Target critic follows the online critic slowly.
    soft_update(member.q_target, member.online_q(), config.polyak)

    return {
        "q_loss": q_loss.item(),
        "v_loss": v_loss.item(),
        "q_grad_norm": float(q_grad),
        "v_grad_norm": float(v_grad),
        "q_mean": q.detach().mean().item(),
    }


@torch.no_grad()
def td_errors(q: nn.Module, v: nn.Module, batch: dict[str, Tensor], discount: float) -> Tensor:
    """Per-example squared TD error (Q(s, z, a) - y)^2 with y from V(s', z'); both models in eval mode."""
    y = td_target(batch["reward"], batch["terminal"], v(batch["next_state"], batch["next_tokens"]), discount)
    return (q(batch["state"], batch["tokens"], batch["actions"]) - y).pow(2)


# ---------------------------------------------------------------------------------------------------
# The Monte-Carlo alternative (the method's later version trains on success-to-go from rollouts)
# ---------------------------------------------------------------------------------------------------


def contrast_loss(q_a: Tensor, q_b: Tensor, return_a: Tensor, return_b: Tensor) -> Tensor:
    """E[((Q(s, z, a) - Q(s, z, b)) - (G_a - G_b))^2] over pairs of chunks a, b drawn from one observation.

    The state's value cancels in each difference, so only how Q depends on the chunk is fit; its minimum
    is the same Q = E[G] as the regression's, so it sharpens the ranking without pulling calibration.
    """
    return ((q_a - q_b) - (return_a - return_b)).pow(2).mean()


def mc_step(member: IQLMember, batch: dict[str, Tensor], config: IQLConfig, pairs: dict[str, Tensor] | None = None) -> dict[str, float]:
    """One Monte-Carlo regression step: L_Q = E[(Q(s, z, a) - G)^2], G the realized discounted return,
    plus `contrast_weight` x `contrast_loss` on `pairs` (chunks a, b from one observation) when given.

    No value model and no bootstrapping; the target critic still follows by Polyak so the two
    targets share the rest of the trainer.
    """
    q = member.q(batch["state"], batch["tokens"], batch["actions"])
    q_loss = (q - batch["return"]).pow(2).mean()
    if pairs is not None and config.contrast_weight > 0:
        both = member.q(pairs["state"].repeat(2, 1), pairs["tokens"].repeat(2, 1, 1), torch.cat([pairs["actions_a"], pairs["actions_b"]]))
        q_a, q_b = both.chunk(2)
        q_loss = q_loss + config.contrast_weight * contrast_loss(q_a, q_b, pairs["return_a"], pairs["return_b"])
    q_grad = _optimize(member, member.q_opt, member.q, q_loss, config.grad_clip)
    soft_update(member.q_target, member.online_q(), config.polyak)
    return {"q_loss": q_loss.item(), "v_loss": float("nan"), "q_grad_norm": float(q_grad), "v_grad_norm": float("nan"),
            "q_mean": q.detach().mean().item()}
