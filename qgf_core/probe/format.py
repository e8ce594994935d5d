"""The terminal rendering of a probe result (a rich table per state, then the averages)."""

from __future__ import annotations

from typing import Any


def _f(x: Any, fmt: str = "{:.2f}") -> str:
    return "–" if x is None else fmt.format(x)


def table_renderables(payload: dict) -> list:
    from rich.table import Table
    from rich.text import Text

    critic = payload.get("critic") is not None
    cfg = payload["config"]
    table = Table(title=f"Probe: {cfg['chunks']} chunks x {cfg['rollouts']} rollouts per state (true success probability p per chunk)",
                  title_justify="left")
    for header in ("State", "Episode", "Frame (s)", "p per chunk", "Mean p", "Best-of-N", "Timeouts", "Exact"):
        table.add_column(header, justify="left" if header in ("Episode", "p per chunk") else "right")
    if critic:
        for header in ("Spearman", "Critic's p", "Regret"):
            table.add_column(header, justify="right")
    for s in payload["states"]:
        episode = f"seed {s['episode_seed']}" + ("" if s["episode_index"] is None else f" (#{s['episode_index']})")
        if s.get("episode_outcome"):
            episode += f", {s['episode_outcome']}"
        exact = s["restore_exact"] and s.get("replay_exact") is not False
        row = [str(s["index"]), episode, f"{s['frame']} ({s['elapsed_s']:.1f})", " ".join(f"{p:.2f}" for p in s["p"]),
               f"{s['mean_p']:.2f}", f"{s['oracle']:.2f}", str(s["timeouts"]), "yes" if exact else "NO"]
        if critic:
            row += [_f(s.get("spearman"), "{:+.2f}"), f"{s['critic_p']:.2f}", f"{s['regret']:.2f}"]
        table.add_row(*row)
    m = payload["summary"]
    lines = []
    if m.get("states"):
        lines.append(
            f"{m['states']} states, {m['rollouts']} rollouts: mean p (the frozen policy) {_f(m['mean_p'])}, best-of-{cfg['chunks']} oracle "
            f"{_f(m['oracle'])} (held-out half {_f(m['oracle_heldout'])} vs {_f(m['mean_p_heldout'])}), headroom {_f(m['headroom'])}, "
            f"p spread {_f(m['p_spread'])} (std {_f(m['p_std'])}); {m['states_with_spread']}/{m['states']} states have chunks that differ; "
            f"{m['timeouts']} timeouts."
        )
        if critic:
            lines.append(
                f"Critic {payload['critic'].get('name')}: Spearman(Q, p) {_f(m['spearman'], '{:+.2f}')} over {m['states_with_spearman']} states "
                f"with a spread, critic's pick p {_f(m['critic_p'])} ({_f(m['critic_gain'], '{:+.2f}')} vs a random chunk), regret "
                f"{_f(m['regret'])}, best chunk picked in {m['critic_picks_best']}/{m['states']} states."
            )
        lines.append(
            f"Wall: {_f(m['wall_per_rollout_s'])} s per rollout ({_f(m['rollouts_per_s'])} rollouts/s, {_f(m['frames_per_s'], '{:.0f}')} "
            f"frames/s); restored states render bit-for-bit: {'yes' if m['restore_exact'] else 'NO'}"
            + ("" if m.get("replay_exact") is None else f"; recorded episodes replay exactly: {'yes' if m['replay_exact'] else 'NO'}") + "."
        )
    lines.append("Best-of-N = max p over the chunks (optimistic with few rollouts); held-out half: the best chunk on the first half of "
                 "the rollouts, scored on the other half.")
    lines += payload.get("notes") or []
    return [table, *(Text(line, style="dim" if line.startswith(("Best-of-N", "Wall")) else None) for line in lines)]
