"""`qgf train`: IQL (or the Monte-Carlo target) over the chunk store, validated every round, the best round
deployed, resumable.

Read top to bottom, as CORL's iql.py reads: `train_critic` is three calls.
  1. `setup_run`: the resume checks, the training and validation splits (`chunks.dataset.TransitionView`),
     K independently seeded members (each its own critic, target critic, value model and optimizers),
     the budget (`--steps` validated every `--eval-every`, or `--epochs` passes: one round per epoch),
     and, when resuming, the members, curves and RNG state of the last finished round.
  2. `train_round`: every member takes the round's optimizer steps (`iql.iql_step` or `iql.mc_step`),
     then each member's validation TD loss and return loss are measured.
  3. `select_and_save`: the round is kept when its validation loss (`iql.select_by`) is the lowest so far
     (or always, with "last"), and the deployed critic is written then; curves and the resumable run state
     are written after every round.

Validation TD loss of a member = sum over *all* validation chunks of (Q(s,z,a) - y)^2, y = r + discount
(1 - d) V(s', z'), with Q and V in eval mode at the end of the round, divided by the number of
validation chunks (sums and counts are added over processes, so it does not depend on sharding).

Devices: one `accelerate.Accelerator` places models and wraps them for DDP under `accelerate launch`;
each process trains on its own shard of every epoch's permutation (batch size is per process); only
the main process writes files. On a single CPU process it is plain PyTorch.
"""
from __future__ import annotations

import copy
import csv
import io
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from qgf_core.critic.artifact import save_critic
from qgf_core.critic.configuration_critic import CriticConfig, IQLConfig
from qgf_core.errors import QGFError
from qgf_core.files import file_sha256, write_bytes_atomic, write_text_atomic
from qgf_core.paths import critic_is_finished as _is_finished

STATE_FILE = "state.pt"


@dataclass
class TrainResult:
    critic_dir: Path
    run_dir: Path
    selected_epoch: int
    val_td_loss: float
    curves: list[dict] = field(default_factory=list)
    examples_per_s: float = float("nan")  # training examples per second over this invocation (all members)


def _clear_unfinished(critic_dir: Path) -> None:
    """Remove what an unfinished run left in its critic directory (never a finished critic)."""
    for name in ("config.json", "model.safetensors", "curves.csv", "curves.png"):
        path = Path(critic_dir) / name
        if path.exists():
            path.unlink()


def mark_finished(critic_dir: Path) -> None:
    """Flag the deployed critic as finished: only then does `--critic latest` pick it."""
    from qgf_core.files import write_json_atomic

    config = json.loads((Path(critic_dir) / "config.json").read_text())
    config["finished"] = True
    write_json_atomic(Path(critic_dir) / "config.json", config)


def make_accelerator(device: str = "auto"):
    """An Accelerator on the requested device ("cpu" forces CPU even where CUDA exists)."""
    from accelerate import Accelerator

    from qgf_core.device import resolve_device

    resolved = resolve_device(device)
    accelerator = Accelerator(cpu=resolved == "cpu")
    if accelerator.num_processes == 1 and resolved != "cpu" and accelerator.device.type != resolved.split(":")[0]:
        raise QGFError(f"Device {device!r} was requested but accelerate placed training on {accelerator.device}; use --device cpu or check `accelerate config`.")
    return accelerator


def epoch_order(n: int, seed: int, epoch: int, rank: int = 0, world: int = 1) -> list[int]:
    """This process's indices for one epoch: a seeded permutation, cut to equal shards (DDP steps stay in lockstep)."""
    import torch

    generator = torch.Generator().manual_seed(seed * 1_000_003 + epoch)
    order = torch.randperm(n, generator=generator)
    per_rank = n // world if world > 1 else n
    return order[: per_rank * world][rank::world].tolist()


def _loader(dataset, indices, batch_size: int, num_workers: int):
    import torch

    subset = torch.utils.data.Subset(dataset, indices)
    # Own generator: otherwise every new loader iterator draws a seed from torch's global RNG, and the
    # dropout sequence would depend on how many loaders were opened (validation, resume).
    return torch.utils.data.DataLoader(
        subset, batch_size=batch_size, shuffle=False, num_workers=num_workers, collate_fn=dataset.collate,
        generator=torch.Generator().manual_seed(0),
    )


def _to(batch: dict, device) -> dict:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def _build_members(critic_config: CriticConfig, iql: IQLConfig, info, accelerator):
    import torch

    from qgf_core.critic.modeling_critic import build_critic, build_value
    from qgf_core.critic_training.iql import IQLMember

    start = _init_weights(iql.init_from, critic_config, info) if iql.init_from else None
    members = []
    for k in range(iql.members):
        torch.manual_seed(iql.seed + k)  # independent initialisation per member
        q = build_critic(critic_config, info.state_dim, info.token_shape, info.action_dim, info.chunk_size)
        if start is not None:  # warm start: member k continues from member k of the earlier critic (cycling)
            q.load_state_dict(start[k % len(start)])
        v = build_value(critic_config, info.state_dim, info.token_shape)
        q_target = copy.deepcopy(q).eval().requires_grad_(False)
        q_opt = torch.optim.AdamW(q.parameters(), lr=iql.lr, weight_decay=iql.weight_decay)
        v_opt = torch.optim.AdamW(v.parameters(), lr=iql.lr, weight_decay=iql.weight_decay)
        members.append(IQLMember(q=q, q_target=q_target, v=v, q_opt=q_opt, v_opt=v_opt))
    return members


def _init_weights(init_from: str, critic_config: CriticConfig, info) -> list[dict]:
    """The per-member Q weights of a deployed critic to start from, after checking it fits this run."""
    from qgf_core.critic.artifact import load_critic, read_critic_config

    config = read_critic_config(init_from)
    if CriticConfig.from_dict(config["architecture"]) != critic_config:
        raise QGFError(f"--init-from {init_from} has another architecture than this run; leave out the architecture options "
                       "(the run takes the preset's), or train from scratch.")
    if (config["state_dim"], tuple(config["token_shape"]), config["action_dim"]) != (info.state_dim, tuple(info.token_shape), info.action_dim):
        raise QGFError(f"--init-from {init_from} was trained on other state / token / action sizes than this chunk store.")
    critic = load_critic(init_from, policy=info.policy, token_form=info.token_form)
    members = critic.members if hasattr(critic, "members") else [critic]
    return [{k: v.clone() for k, v in m.state_dict().items()} for m in members]


def lineage(init_from: str | None, store_sessions: dict) -> list[dict]:
    """The rounds a critic learned from: its starting critic's rounds, then this run's chunk store
    (each session's condition, critic and episodes), so provenance names every round of the loop."""
    rounds: list[dict] = []
    if init_from:
        from qgf_core.critic.artifact import read_critic_config

        start = read_critic_config(init_from)
        rounds = list(start.get("lineage") or [{"round": 0, "critic": Path(init_from).name, "data": start.get("chunk_file"),
                                                "validation_episodes": (start.get("quality") or {}).get("val_episodes")}])
    rounds.append({"round": len(rounds), "init_from": Path(init_from).name if init_from else None,
                   "sessions": {name: {k: v for k, v in s.items() if k in ("condition", "critic", "beta", "episodes")}
                                for name, s in store_sessions.items()}})
    return rounds


def _prepare(members, accelerator) -> None:
    for m in members:
        m.q, m.v, m.q_opt, m.v_opt = accelerator.prepare(m.q, m.v, m.q_opt, m.v_opt)
        m.q_target.to(accelerator.device)
        m.accelerator = accelerator


def _member_state(m) -> dict:
    return {
        "q": m.online_q().state_dict(),
        "q_target": m.q_target.state_dict(),
        "v": m.online_v().state_dict(),
        "q_opt": m.q_opt.state_dict(),
        "v_opt": m.v_opt.state_dict(),
    }


def _load_member_state(m, state: dict) -> None:
    """After `_prepare`: weights into the unwrapped models; optimizer state is moved to each parameter's device."""
    m.online_q().load_state_dict(state["q"])
    m.q_target.load_state_dict(state["q_target"])
    m.online_v().load_state_dict(state["v"])
    m.q_opt.load_state_dict(state["q_opt"])
    m.v_opt.load_state_dict(state["v_opt"])


def _rng_state() -> dict:
    import torch

    state = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict) -> None:
    import torch

    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _save_run_state(run_dir: Path, payload: dict) -> None:
    import torch

    run_dir.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    write_bytes_atomic(run_dir / STATE_FILE, buffer.getvalue())


def load_run_state(run_dir: Path) -> dict | None:
    import torch

    path = Path(run_dir) / STATE_FILE
    if not path.exists():
        return None
    return torch.load(path, map_location="cpu", weights_only=True)


def validation_td_loss(member, loader, discount: float, accelerator) -> float:
    """Mean over all validation chunks (all processes) of (Q(s,z,a) - r - discount (1-d) V(s',z'))^2."""
    import torch

    from qgf_core.critic_training.iql import td_errors

    q, v = member.online_q(), member.online_v()
    q_mode, v_mode = q.training, v.training
    q.eval(), v.eval()
    total = torch.zeros(2, dtype=torch.float64, device=accelerator.device)
    with torch.no_grad():
        for batch in loader:
            err = td_errors(q, v, _to(batch, accelerator.device), discount)
            total[0] += err.double().sum()
            total[1] += err.numel()
    q.train(q_mode), v.train(v_mode)
    total = accelerator.reduce(total, reduction="sum")
    return float(total[0] / total[1])


def validation_return_loss(member, loader, accelerator) -> float:
    """Mean over all validation chunks of (Q(s,z,a) - G)^2, G the realized discounted return.

    Unlike the TD loss, a shared offset c in Q costs c^2 on every chunk here, so selecting by it cannot
    keep an offset critic.
    """
    import torch

    q = member.online_q()
    mode = q.training
    q.eval()
    total = torch.zeros(2, dtype=torch.float64, device=accelerator.device)
    with torch.no_grad():
        for batch in loader:
            batch = _to(batch, accelerator.device)
            err = (q(batch["state"], batch["tokens"], batch["actions"]) - batch["return"]).pow(2)
            total[0] += err.double().sum()
            total[1] += err.numel()
    q.train(mode)
    total = accelerator.reduce(total, reduction="sum")
    return float(total[0] / total[1])


def write_curves(critic_dir: Path, curves: list[dict], selected_epoch: int) -> None:
    """curves.csv (one row per finished epoch) and curves.png (losses; the selected epoch marked)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    critic_dir.mkdir(parents=True, exist_ok=True)
    columns = list(curves[0].keys())
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    writer.writerows(curves)
    write_text_atomic(critic_dir / "curves.csv", text.getvalue())

    by_step = "step" in curves[0]
    xs = [row["step" if by_step else "epoch"] for row in curves]
    xlabel = "optimizer step" if by_step else "epoch"
    fig, (ax_train, ax_val) = plt.subplots(1, 2, figsize=(9, 3.5))
    for key, label in (("train_q_loss", "L_Q (train)"), ("train_v_loss", "L_V (train)")):
        if any(math.isfinite(row.get(key, float("nan"))) for row in curves):
            ax_train.plot(xs, [row[key] for row in curves], marker="o", label=label)
    ax_train.set_xlabel(xlabel), ax_train.set_yscale("log"), ax_train.legend(), ax_train.set_title("training losses")
    best = next(row for row in curves if row["epoch"] == selected_epoch)
    for key, label in (("val_td_loss", "validation TD loss"), ("val_return_loss", "validation return loss")):
        if any(math.isfinite(row.get(key, float("nan"))) for row in curves):
            ax_val.plot(xs, [row[key] for row in curves], marker="o", label=label)
    sel_key = "val_return_loss" if math.isfinite(best.get("val_return_loss", float("nan"))) and best.get("selected_by") == "return" else "val_td_loss"
    ax_val.scatter([best["step" if by_step else "epoch"]], [best[sel_key]], color="red", zorder=3, label=f"selected ({xlabel} {best['step' if by_step else 'epoch']})")
    ax_val.set_xlabel(xlabel), ax_val.set_yscale("log"), ax_val.legend(), ax_val.set_title("validation losses")
    from matplotlib.ticker import MaxNLocator

    for ax in (ax_train, ax_val):
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=100)
    plt.close(fig)
    write_bytes_atomic(critic_dir / "curves.png", buffer.getvalue())


def _losses(*figures: tuple[str, float, int], sep: str = " ") -> str:
    """"L_Q 0.1234 val return 0.0567": only the losses the target computes (the Monte-Carlo target has no value
    model and no TD loss, whose NaN placeholders are left out)."""
    return sep.join(f"{name} {value:.{digits}f}" for name, value, digits in figures if math.isfinite(value))


@dataclass
class TrainingRun:
    """What one `qgf train` run holds from its setup to its last round (built by `setup_run`)."""

    chunk_file: Path
    critic_dir: Path
    run_dir: Path
    critic_config: CriticConfig
    iql: IQLConfig
    info: Any  # ChunkStoreInfo of the training split: dimensions, token form, policy
    chunk_sha: str
    train_set: Any  # TransitionView of the training split
    val_loader: Any  # this process's shard of the validation split
    accelerator: Any
    members: list  # IQLMember per ensemble member (prepared by the accelerator)
    step_fn: Callable  # iql.iql_step or iql.mc_step
    steps_per_epoch: int
    eval_every: int  # optimizer steps per round (a round ends with validation and, maybe, a saved critic)
    total_steps: int
    rounds: int
    start_round: int = 0  # rounds already finished (resumed runs)
    curves: list[dict] = field(default_factory=list)
    best_epoch: int = 0  # the round of the deployed critic
    best_loss: float = float("inf")
    closers: list = field(default_factory=list)
    lineage: list = field(default_factory=list)  # the rounds of the loop this critic learned from (see `lineage`)

    @property
    def main(self) -> bool:
        return self.accelerator.is_main_process

    @property
    def rank_world(self) -> tuple[int, int]:
        return self.accelerator.process_index, self.accelerator.num_processes

    def close(self) -> None:
        for dataset in self.closers:
            dataset.close()


@dataclass
class RoundResult:
    """One round's figures: its row of curves.csv, each member's validation TD loss, the training work."""

    row: dict
    td_losses: list[float]
    examples: int  # training examples over all processes and members
    train_seconds: float  # the optimizer steps' wall time (validation excluded)


def _settings_to_resume(critic_dir: Path, run_dir: Path, critic_config: CriticConfig, iql: IQLConfig, resume: bool, console):
    """(saved run state or None, critic config, IQL config): refuses what cannot be started or resumed."""
    saved = load_run_state(run_dir) if resume else None
    if resume and saved is None:
        if not critic_dir.exists() and not run_dir.exists():
            raise QGFError(f"Nothing to resume: no run named {critic_dir.name!r} exists ({run_dir / STATE_FILE} is missing); start the run without --resume.")
        if _is_finished(critic_dir):
            raise QGFError(f"Critic {critic_dir.name!r} is finished and its run state {run_dir / STATE_FILE} is gone; train a new one with another --name.")
        # Killed before its first validation: nothing was kept, so resuming is starting over (no dead end).
        if console is not None:
            console.print(f"[yellow]Run {critic_dir.name!r} stopped before its first checkpoint; starting it from the beginning.[/yellow]")
        _clear_unfinished(critic_dir)
    if not resume and ((run_dir / STATE_FILE).exists() or (critic_dir / "config.json").exists()):
        raise QGFError(f"A run named {critic_dir.name!r} already exists ({critic_dir} or {run_dir}); pass --resume to continue it or choose another --name.")
    if saved is not None:
        # The run's own settings win; only the budget (epochs or steps) may be raised.
        epochs, steps = iql.epochs, iql.steps
        critic_config = CriticConfig.from_dict(saved["critic_config"])
        iql = IQLConfig.from_dict({**saved["iql_config"], "epochs": epochs, **({"steps": steps} if steps is not None else {})})
    return saved, critic_config, iql


def setup_run(chunk_file, critic_dir, run_dir, critic_config: CriticConfig, iql: IQLConfig, *, device: str, resume: bool, console) -> TrainingRun:
    """Data, models, optimizers and the step budget of a run; a resumed run gets its members, curves and RNG back."""
    import torch

    from qgf_core.chunks.dataset import ChunkDataset, TransitionView
    from qgf_core.chunks.schema import TRAIN, VAL
    from qgf_core.critic_training.iql import iql_step, mc_step

    saved, critic_config, iql = _settings_to_resume(critic_dir, run_dir, critic_config, iql, resume, console)

    train_set, val_set = ChunkDataset(chunk_file, TRAIN), ChunkDataset(chunk_file, VAL)
    info = train_set.info
    if len(train_set) == 0 or len(val_set) == 0:
        raise QGFError(
            f"{chunk_file} has {len(train_set)} training and {len(val_set)} validation chunks; both splits are needed "
            "(label more episodes, then re-run `qgf align`)."
        )
    train_set, val_set = TransitionView(train_set, iql.discount), TransitionView(val_set, iql.discount)
    chunk_sha = file_sha256(chunk_file)
    if saved is not None and saved["chunk_file_sha"] != chunk_sha:
        raise QGFError(f"{chunk_file} changed since run {run_dir.name!r} started (sha256 differs); start a new run with another --name.")
    if iql.contrast_weight > 0 and not train_set.same_observation_groups():
        raise QGFError(f"--contrast-weight needs chunks drawn from one observation with different outcomes, and {chunk_file} has none "
                       "in its training split; record critic data with `qgf record --scene-repeats K`.")

    accelerator = make_accelerator(device)
    members = _build_members(critic_config, iql, info, accelerator)
    _prepare(members, accelerator)
    torch.manual_seed(iql.seed)  # dropout draws
    rank, world = accelerator.process_index, accelerator.num_processes
    steps_per_epoch = -(-len(epoch_order(len(train_set), iql.seed, 0, rank, world)) // iql.batch_size)
    # The budget in optimizer steps per member, validated every `eval_every` steps ("rounds"); epoch mode is
    # the special case of one round per epoch. Curves, selection and resuming all count rounds.
    if iql.steps is not None:
        eval_every, total_steps = iql.eval_every or max(1, iql.steps // 20), iql.steps
    else:
        eval_every, total_steps = steps_per_epoch, iql.epochs * steps_per_epoch
    run = TrainingRun(
        chunk_file=chunk_file, critic_dir=critic_dir, run_dir=run_dir, critic_config=critic_config, iql=iql, info=info,
        chunk_sha=chunk_sha, train_set=train_set,
        val_loader=_loader(val_set, list(range(rank, len(val_set), world)), max(iql.batch_size, 256), iql.num_workers),
        accelerator=accelerator, members=members, step_fn=mc_step if iql.target == "mc" else iql_step,
        steps_per_epoch=steps_per_epoch, eval_every=eval_every, total_steps=total_steps, rounds=-(-total_steps // eval_every),
        closers=[train_set, val_set],
    )
    from qgf_core.chunks.store import open_store

    with open_store(chunk_file) as store:
        run.lineage = lineage(iql.init_from, store.sessions())
    if saved is not None:
        for m, state in zip(members, saved["members"], strict=True):
            _load_member_state(m, state)
        run.curves, run.best_epoch, run.best_loss, run.start_round = saved["curves"], saved["best_epoch"], saved["best_val_td_loss"], saved["epoch"]
        _set_rng_state(saved["rng"])
        if run.start_round >= run.rounds:
            what = "--steps" if iql.steps is not None else "--epochs"
            raise QGFError(f"Run {run_dir.name!r} has already finished its {total_steps} steps; pass a larger {what} to continue it.")
    for m in members:
        m.q.train(), m.v.train()
    return run


def _member_batches(run: TrainingRun, k: int, first_step: int):
    """Member k's batches from global step `first_step` on: its epoch permutations back to back."""
    iql, (rank, world) = run.iql, run.rank_world
    epoch, offset = first_step // run.steps_per_epoch + 1, first_step % run.steps_per_epoch
    while True:
        indices = epoch_order(len(run.train_set), iql.seed + k, epoch, rank, world)[offset * iql.batch_size:]
        yield from _loader(run.train_set, indices, iql.batch_size, iql.num_workers)
        epoch, offset = epoch + 1, 0


def train_round(run: TrainingRun, rnd: int, on_step: Callable[[int, int, dict, float], None] | None = None) -> RoundResult:
    """Round `rnd`: every member takes the round's optimizer steps, then every member is validated.
    `on_step(k, step, stats, examples_per_s)` follows the steps (the progress bar)."""
    import numpy as np

    from qgf_core.critic_training.iql import scheduled_lr

    iql, device, world = run.iql, run.accelerator.device, run.rank_world[1]
    started = time.perf_counter()
    first, last = (rnd - 1) * run.eval_every, min(rnd * run.eval_every, run.total_steps)
    sums = {"q_loss": 0.0, "v_loss": 0.0, "q_mean": 0.0}
    n_steps, examples = 0, 0
    for k, member in enumerate(run.members):
        stream = _member_batches(run, k, first)
        for step in range(first + 1, last + 1):
            batch = next(stream)
            lr = scheduled_lr(iql.lr, step - 1, run.total_steps, iql.lr_schedule)  # from the step, so a resumed run agrees
            for opt in (member.q_opt, member.v_opt):
                for group in opt.param_groups:
                    group["lr"] = lr
            if iql.contrast_weight > 0:  # seeded by (member, step): a resumed run draws the same pairs
                pairs = _to(run.train_set.contrast_batch(np.random.default_rng([iql.seed + k, step]), iql.contrast_pairs), device)
                stats = run.step_fn(member, _to(batch, device), iql, pairs)
            else:
                stats = run.step_fn(member, _to(batch, device), iql)
            for key in sums:
                sums[key] += stats[key]
            n_steps += 1
            examples += len(batch["reward"]) * world
            if on_step is not None:
                on_step(k, step, stats, examples / max(time.perf_counter() - started, 1e-9))
    train_time = time.perf_counter() - started

    td_losses = ([validation_td_loss(m, run.val_loader, iql.discount, run.accelerator) for m in run.members]
                 if iql.target == "iql" else [float("nan")] * len(run.members))
    return_losses = [validation_return_loss(m, run.val_loader, run.accelerator) for m in run.members]
    row = {
        "epoch": rnd,
        "train_q_loss": sums["q_loss"] / n_steps,
        "train_v_loss": sums["v_loss"] / n_steps,
        "val_td_loss": sum(td_losses) / len(td_losses),
        "step": last,
        "val_return_loss": sum(return_losses) / len(return_losses),
        "selected_by": iql.select_by,
        "train_q_mean": sums["q_mean"] / n_steps,
        "examples_per_s": examples / train_time,
        "seconds": time.perf_counter() - started,
    }
    if len(run.members) > 1:
        row.update({f"val_td_loss_{k}": loss for k, loss in enumerate(td_losses)})
    return RoundResult(row=row, td_losses=td_losses, examples=examples, train_seconds=train_time)


def select_and_save(run: TrainingRun, result: RoundResult) -> bool:
    """Keep the round when it is the best so far (`iql.select_by`) and write the deployed critic then; write
    the curves and the resumable run state after every round. Returns whether the round was kept."""
    from qgf_core.critic.modeling_critic import CriticEnsemble

    iql, row, td_losses = run.iql, result.row, result.td_losses
    rnd = row["epoch"]
    run.curves.append(row)
    score = row["val_td_loss"] if iql.select_by == "td" else row["val_return_loss"]
    # "last": a flat, noisy validation loss would pick a round by chance (and, with the contrast loss,
    # often an early one that does not rank chunks yet); keep the end of the budget instead.
    improved = score < run.best_loss or iql.select_by == "last"
    if improved:
        run.best_epoch, run.best_loss = rnd, score
    if run.main:
        info = run.info
        if improved:
            save_critic(
                run.critic_dir,
                CriticEnsemble([m.online_q() for m in run.members]),
                state_dim=info.state_dim,
                action_dim=info.action_dim,
                chunk_size=info.chunk_size,
                token_shape=info.token_shape,
                token_form=info.token_form,
                policy=info.policy,
                chunk_file=str(run.chunk_file),
                chunk_file_sha=run.chunk_sha,
                selected_epoch=run.best_epoch,
                val_td_loss=row["val_td_loss"],
                train={**iql.to_dict(), "world_size": run.rank_world[1]},
                extra={"val_td_loss_members": td_losses, "selected_step": row["step"], "val_return_loss": row["val_return_loss"],
                       "selected_by": iql.select_by, "finished": False, "lineage": run.lineage},
            )
        write_curves(run.critic_dir, run.curves, run.best_epoch)
        _save_run_state(
            run.run_dir,
            {
                "epoch": rnd,
                "members": [_member_state(m) for m in run.members],
                "rng": _rng_state(),
                "curves": run.curves,
                "best_epoch": run.best_epoch,
                "best_val_td_loss": run.best_loss,
                "critic_config": run.critic_config.to_dict(),
                "iql_config": iql.to_dict(),
                "chunk_file": str(run.chunk_file),
                "chunk_file_sha": run.chunk_sha,
            },
        )
    run.accelerator.wait_for_everyone()
    return improved


def train_critic(
    chunk_file: str | os.PathLike,
    critic_dir: str | os.PathLike,
    run_dir: str | os.PathLike,
    critic_config: CriticConfig | None = None,
    iql: IQLConfig | None = None,
    *,
    device: str = "auto",
    resume: bool = False,
    show_progress: bool = True,
    console=None,
) -> TrainResult:
    """Train K critics on `chunk_file` (IQL, or Monte-Carlo returns with `iql.target="mc"`) and deploy the
    round with the lowest validation loss (`iql.select_by`) to `critic_dir`; `iql.steps` sets the budget
    in optimizer steps, otherwise `iql.epochs` passes."""
    from qgf_core.progress import progress

    run = setup_run(Path(chunk_file), Path(critic_dir), Path(run_dir), critic_config or CriticConfig(), iql or IQLConfig(),
                    device=device, resume=resume, console=console)
    iql, show = run.iql, show_progress and run.main
    unit = "round" if iql.steps is not None else "epoch"
    examples, train_seconds = 0, 0.0
    with progress(console) as bar:
        task = bar.add_task("train", total=max(run.total_steps - run.start_round * run.eval_every, 0) * iql.members, info="", visible=show)
        for rnd in range(run.start_round + 1, run.rounds + 1):

            def on_step(k: int, step: int, stats: dict, rate: float, rnd: int = rnd) -> None:
                member = f" member {k + 1}/{iql.members}" if iql.members > 1 else ""
                bar.update(task, advance=1, info=f"{unit} {rnd}/{run.rounds}{member} step {step}/{run.total_steps} "
                           f"{_losses(('L_Q', stats['q_loss'], 4), ('L_V', stats['v_loss'], 4))} {rate:.0f} ex/s")

            result = train_round(run, rnd, on_step)
            examples, train_seconds = examples + result.examples, train_seconds + result.train_seconds
            kept = select_and_save(run, result)
            row = result.row
            if show and console is not None:
                console.print(
                    f"{unit} {rnd} (step {row['step']}): "
                    + _losses(("L_Q", row["train_q_loss"], 5), ("L_V", row["train_v_loss"], 5), ("val TD", row["val_td_loss"], 5),
                              ("val return", row["val_return_loss"], 5), sep="  ")
                    + f"{'  (kept)' if kept else ''}  {row['examples_per_s']:.0f} ex/s"
                )
    run.close()
    if run.main:
        mark_finished(run.critic_dir)
    return TrainResult(
        critic_dir=run.critic_dir,
        run_dir=run.run_dir,
        selected_epoch=run.best_epoch,
        val_td_loss=run.best_loss,
        curves=run.curves,
        examples_per_s=examples / train_seconds if train_seconds else float("nan"),
    )
