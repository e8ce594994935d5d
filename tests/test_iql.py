"""IQL pieces against hand computations, and IQL at expectile 0.5 against Monte-Carlo returns."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from torch import nn

from qgf_core.critic.configuration_critic import CriticConfig, IQLConfig
from qgf_core.critic_training.iql import IQLMember, expectile_loss, iql_step, scheduled_lr, soft_update, td_target

torch.set_num_threads(1)


def test_expectile_loss_matches_hand_computation():
    diff = torch.tensor([1.0, -2.0, 0.5, 0.0])
    # weights 0.7 (>0), 0.3 (<0), 0.7 (>0), 0.3 (delta <= 0 gets 1 - expectile, as in the paper)
    expected = (0.7 * 1.0 + 0.3 * 4.0 + 0.7 * 0.25 + 0.3 * 0.0) / 4
    assert expectile_loss(diff, 0.7).item() == pytest.approx(expected, abs=1e-7)
    assert expectile_loss(diff, 0.5).item() == pytest.approx(0.5 * (1 + 4 + 0.25) / 4, abs=1e-7)


def test_cosine_schedule_anneals_from_the_base_rate_to_zero_and_constant_stays():
    total = 10
    cosine = [scheduled_lr(3e-4, step, total, "cosine") for step in range(total + 1)]
    assert cosine[0] == pytest.approx(3e-4) and cosine[5] == pytest.approx(1.5e-4) and cosine[-1] == pytest.approx(0.0, abs=1e-12)
    assert all(a > b for a, b in zip(cosine, cosine[1:]))
    assert {scheduled_lr(3e-4, step, total, "constant") for step in range(total + 1)} == {3e-4}


def test_td_target_matches_hand_computation():
    reward = torch.tensor([1.0, 0.0, 0.5])
    terminal = torch.tensor([1.0, 0.0, 0.0])
    next_v = torch.tensor([5.0, 2.0, -1.0])
    y = td_target(reward, terminal, next_v, 0.99)
    assert torch.allclose(y, torch.tensor([1.0, 1.98, 0.5 - 0.99]), atol=1e-7)


def test_soft_update_is_exactly_the_polyak_rule():
    torch.manual_seed(0)
    online, target = nn.Linear(4, 3), nn.Linear(4, 3)
    before = [p.detach().clone() for p in target.parameters()]
    soft_update(target, online, 0.005)
    for t, b, o in zip(target.parameters(), before, online.parameters()):
        assert torch.equal(t, b * (1 - 0.005) + 0.005 * o)
    # One hand-checked number: 1 -> 0.995 * 1 + 0.005 * 3 = 1.01
    a, b = nn.Parameter(torch.ones(1)), nn.Parameter(torch.full((1,), 3.0))
    holder_t, holder_o = nn.ParameterList([a]), nn.ParameterList([b])
    soft_update(holder_t, holder_o, 0.005)
    assert a.item() == pytest.approx(1.01, abs=1e-6)


class TableQ(nn.Module):
    """Lookup-table Q(s, a): state index in state[:, 0], action index in actions[:, 0, 0]; tokens ignored."""

    def __init__(self, n_states: int, n_actions: int):
        super().__init__()
        self.table = nn.Parameter(torch.zeros(n_states, n_actions))

    def forward(self, state, tokens, actions):
        return self.table[state[:, 0].long(), actions[:, 0, 0].long()]


class TableV(nn.Module):
    def __init__(self, n_states: int):
        super().__init__()
        self.table = nn.Parameter(torch.zeros(n_states))

    def forward(self, state, tokens):
        return self.table[state[:, 0].long()]


def _member(q: nn.Module, v: nn.Module, lr: float, opt=torch.optim.Adam) -> IQLMember:
    q_target = copy.deepcopy(q).eval().requires_grad_(False)
    return IQLMember(q=q, q_target=q_target, v=v, q_opt=opt(q.parameters(), lr=lr), v_opt=opt(v.parameters(), lr=lr))


def test_step_uses_target_critic_for_v_and_the_updated_v_for_q():
    torch.manual_seed(0)
    q, v = TableQ(3, 2), TableV(3)
    with torch.no_grad():
        q.table.copy_(torch.randn(3, 2))
        v.table.copy_(torch.randn(3))
    member = _member(q, v, lr=0.1, opt=torch.optim.SGD)
    with torch.no_grad():
        member.q_target.table.copy_(torch.randn(3, 2))  # differs from the online critic on purpose
    batch = {
        "state": torch.tensor([[0.0], [1.0], [2.0], [1.0]]),
        "tokens": torch.randn(4, 2, 3),
        "actions": torch.tensor([0.0, 1.0, 1.0, 0.0]).view(4, 1, 1),
        "reward": torch.tensor([0.0, 0.0, 1.0, 0.0]),
        "terminal": torch.tensor([0.0, 0.0, 1.0, 0.0]),
        "next_state": torch.tensor([[1.0], [2.0], [2.0], [0.0]]),
        "next_tokens": torch.randn(4, 2, 3),
    }
    config = IQLConfig(expectile=0.7, discount=0.9, polyak=0.1)
    q_before, qbar_before, v_before = q.table.detach().clone(), member.q_target.table.detach().clone(), v.table.detach().clone()
    stats = iql_step(member, batch, config)

    s, a, s2 = batch["state"][:, 0].long(), batch["actions"][:, 0, 0].long(), batch["next_state"][:, 0].long()
    expected_v_loss = expectile_loss(qbar_before[s, a] - v_before[s], 0.7)  # target critic, not online
    assert stats["v_loss"] == pytest.approx(expected_v_loss.item(), abs=1e-6)
    y = td_target(batch["reward"], batch["terminal"], v.table.detach()[s2], 0.9)  # V after this step's update
    assert not torch.equal(v.table.detach(), v_before)
    assert stats["q_loss"] == pytest.approx((q_before[s, a] - y).pow(2).mean().item(), abs=1e-6)
    assert torch.allclose(member.q_target.table, 0.9 * qbar_before + 0.1 * q.table.detach(), atol=1e-7)


# --- A tabular chain with known values -------------------------------------------------------------
# States 0..L-1. Action 1 moves right; from the last state it ends the episode with reward 1.
# Action 0 ends the episode with reward 0 with probability 1/2, else stays. Behaviour: P(a=1) = 0.6.
L, P_RIGHT, GAMMA = 3, 0.6, 0.9


def _chain_episodes(n_episodes: int, rng: np.random.Generator):
    """Transitions (s, a, r, d, s') and the Monte-Carlo return of each visit."""
    rows, returns = [], []
    for _ in range(n_episodes):
        s, episode = 0, []
        while True:
            a = int(rng.random() < P_RIGHT)
            if a == 1:
                done, r, s2 = s == L - 1, float(s == L - 1), min(s + 1, L - 1)
            else:
                done, r, s2 = bool(rng.random() < 0.5), 0.0, s
            episode.append((s, a, r, float(done), s2))
            s = s2
            if done:
                break
        g = 0.0
        for s, a, r, d, s2 in reversed(episode):
            g = r + GAMMA * g
            rows.append((s, a, r, d, s2))
            returns.append(g)
    return np.array(rows, dtype=np.float32), np.array(returns)


def _chain_batch(rows: np.ndarray, token_shape, rng):
    n = len(rows)
    return {
        "state": torch.from_numpy(rows[:, 0:1].copy()),
        "tokens": torch.from_numpy(rng.standard_normal((n, *token_shape)).astype(np.float32)),
        "actions": torch.from_numpy(rows[:, 1].copy()).view(n, 1, 1),
        "reward": torch.from_numpy(rows[:, 2].copy()),
        "terminal": torch.from_numpy(rows[:, 3].copy()),
        "next_state": torch.from_numpy(rows[:, 4:5].copy()),
        "next_tokens": torch.from_numpy(rng.standard_normal((n, *token_shape)).astype(np.float32)),
    }


def _mc_values(rows, returns):
    q_mc = np.array([[returns[(rows[:, 0] == s) & (rows[:, 1] == a)].mean() for a in range(2)] for s in range(L)])
    v_mc = np.array([returns[rows[:, 0] == s].mean() for s in range(L)])
    return q_mc, v_mc


def test_expectile_half_recovers_monte_carlo_returns_on_a_tabular_chain():
    rng = np.random.default_rng(0)
    rows, returns = _chain_episodes(3000, rng)
    q_mc, v_mc = _mc_values(rows, returns)
    batch = _chain_batch(rows, (2, 3), rng)  # full batch: the fixed point is the data's own Bellman equation
    member = _member(TableQ(L, 2), TableV(L), lr=0.05)
    config = IQLConfig(expectile=0.5, discount=GAMMA, polyak=0.1, grad_clip=1e6)  # faster target than 0.005: a short test
    for _ in range(500):
        iql_step(member, batch, config)
    # Tolerance 0.02: the fixed point reached (measured max errors 0.005 V, 0.012 Q) is the data's own
    # Bellman solution, which differs from every-visit MC averages over ~8,600 visits by about 0.01.
    assert np.abs(member.v.table.detach().numpy() - v_mc).max() < 0.02, (member.v.table, v_mc)
    assert np.abs(member.q.table.detach().numpy() - q_mc).max() < 0.02, (member.q.table, q_mc)


def test_expectile_half_with_the_transformer_critic_and_random_tokens():
    """The real ChunkCritic / ValueModel (tiny) read the state through random visual tokens and still recover MC values."""
    from qgf_core.critic.modeling_critic import build_critic, build_value

    rng = np.random.default_rng(1)
    rows, returns = _chain_episodes(600, rng)
    q_mc, v_mc = _mc_values(rows, returns)
    one_hot = np.eye(L, dtype=np.float32)
    config = CriticConfig(dim_model=32, n_layers=1, n_heads=2, dim_feedforward=64, dropout=0.0)
    torch.manual_seed(0)
    q, v = build_critic(config, L, (2, 3), 1, chunk_size=1), build_value(config, L, (2, 3))
    member = _member(q, v, lr=3e-3, opt=torch.optim.AdamW)
    steps, batch_size = 300, 64
    # Linear learning-rate decay (test only) so the last steps average out minibatch noise.
    schedules = [torch.optim.lr_scheduler.LambdaLR(o, lambda i: 1 - i / steps) for o in (member.q_opt, member.v_opt)]
    iql = IQLConfig(expectile=0.5, discount=GAMMA, polyak=0.1)
    for _ in range(steps):
        idx = rng.integers(0, len(rows), batch_size)
        batch = _chain_batch(rows[idx], (2, 3), rng)
        batch["state"] = torch.from_numpy(one_hot[rows[idx, 0].astype(int)])
        batch["next_state"] = torch.from_numpy(one_hot[rows[idx, 4].astype(int)])
        iql_step(member, batch, iql)
        for schedule in schedules:
            schedule.step()
    q.eval(), v.eval()
    with torch.no_grad():
        states = torch.from_numpy(one_hot).repeat_interleave(2, 0)
        actions = torch.tensor([0.0, 1.0] * L).view(-1, 1, 1)
        tokens = torch.from_numpy(rng.standard_normal((2 * L, 2, 3)).astype(np.float32))
        q_learned = q(states, tokens, actions).view(L, 2).numpy()
        v_learned = v(torch.from_numpy(one_hot), tokens[:L]).numpy()
    # Looser tolerance than the table (0.06; measured max errors 0.012 V, 0.037 Q): minibatch noise of a small network.
    assert np.abs(v_learned - v_mc).max() < 0.06, (v_learned, v_mc)
    assert np.abs(q_learned - q_mc).max() < 0.06, (q_learned, q_mc)
