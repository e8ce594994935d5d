"""`qgf train`: IQL over the chunk store, validation TD loss per epoch, keep the lowest, resumable.

Read top to bottom: `train_critic` builds K independently seeded members (each its own critic, target
critic, value model and optimizers), then per epoch trains every member for one pass over the training
split, measures each member's validation TD loss, writes the deployed critic when the mean validation
TD loss over members is the lowest so far, and saves the resumable state of the finished epoch.

Validation TD loss of a member = sum over *all* validation chunks of (Q(s,z,a) - y)^2, y = r + discount
(1 - d) V(s', z'), with Q and V in eval mode at the end of the epoch, divided by the number of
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
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from qgf_core.critic.artifact import atomic_write_text, file_sha256, save_critic
from qgf_core.critic.configuration_critic import CriticConfig, IQLConfig
from qgf_core.errors import QGFError

STATE_FILE = "state.pt"


@dataclass
class TrainResult:
    critic_dir: Path
    run_dir: Path
    selected_epoch: int
    val_td_loss: float
    curves: list[dict] = field(default_factory=list)
    examples_per_s: float = float("nan")  # training examples per second over this invocation (all members)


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

    from qgf_core.critic.iql import IQLMember
    from qgf_core.critic.modeling_critic import build_critic, build_value

    members = []
    for k in range(iql.members):
        torch.manual_seed(iql.seed + k)  # independent initialisation per member
        q = build_critic(critic_config, info.state_dim, info.token_shape, info.action_dim, info.chunk_size)
        v = build_value(critic_config, info.state_dim, info.token_shape)
        q_target = copy.deepcopy(q).eval().requires_grad_(False)
        q_opt = torch.optim.AdamW(q.parameters(), lr=iql.lr, weight_decay=iql.weight_decay)
        v_opt = torch.optim.AdamW(v.parameters(), lr=iql.lr, weight_decay=iql.weight_decay)
        members.append(IQLMember(q=q, q_target=q_target, v=v, q_opt=q_opt, v_opt=v_opt))
    return members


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
    tmp = run_dir / f".{STATE_FILE}.tmp"
    tmp.write_bytes(buffer.getvalue())
    os.replace(tmp, run_dir / STATE_FILE)


def load_run_state(run_dir: Path) -> dict | None:
    import torch

    path = Path(run_dir) / STATE_FILE
    if not path.exists():
        return None
    return torch.load(path, map_location="cpu", weights_only=True)


def validation_td_loss(member, loader, discount: float, accelerator) -> float:
    """Mean over all validation chunks (all processes) of (Q(s,z,a) - r - discount (1-d) V(s',z'))^2."""
    import torch

    from qgf_core.critic.iql import td_errors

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
    atomic_write_text(critic_dir / "curves.csv", text.getvalue())

    epochs = [row["epoch"] for row in curves]
    fig, (ax_train, ax_val) = plt.subplots(1, 2, figsize=(9, 3.5))
    ax_train.plot(epochs, [row["train_q_loss"] for row in curves], marker="o", label="L_Q (train)")
    ax_train.plot(epochs, [row["train_v_loss"] for row in curves], marker="o", label="L_V (train)")
    ax_train.set_xlabel("epoch"), ax_train.set_yscale("log"), ax_train.legend(), ax_train.set_title("training losses")
    ax_val.plot(epochs, [row["val_td_loss"] for row in curves], marker="o", label="validation TD loss")
    best = next(row for row in curves if row["epoch"] == selected_epoch)
    ax_val.scatter([selected_epoch], [best["val_td_loss"]], color="red", zorder=3, label=f"selected (epoch {selected_epoch})")
    ax_val.set_xlabel("epoch"), ax_val.set_yscale("log"), ax_val.legend(), ax_val.set_title("validation TD loss")
    from matplotlib.ticker import MaxNLocator

    for ax in (ax_train, ax_val):
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=100)
    plt.close(fig)
    tmp = critic_dir / ".curves.png.tmp"
    tmp.write_bytes(buffer.getvalue())
    os.replace(tmp, critic_dir / "curves.png")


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
    """Train K IQL critics on `chunk_file`; deploy the lowest-validation-TD-loss epoch to `critic_dir`."""
    import torch

    from qgf_core.chunks.dataset import ChunkDataset
    from qgf_core.chunks.schema import TRAIN, VAL
    from qgf_core.critic.iql import iql_step
    from qgf_core.critic.modeling_critic import CriticEnsemble
    from qgf_core.progress import progress

    chunk_file, critic_dir, run_dir = Path(chunk_file), Path(critic_dir), Path(run_dir)
    critic_config, iql = critic_config or CriticConfig(), iql or IQLConfig()

    saved = load_run_state(run_dir) if resume else None
    if resume and saved is None:
        raise QGFError(f"Nothing to resume: {run_dir / STATE_FILE} does not exist; start the run without --resume.")
    if not resume and ((run_dir / STATE_FILE).exists() or (critic_dir / "config.json").exists()):
        raise QGFError(f"A run named {critic_dir.name!r} already exists ({critic_dir} or {run_dir}); pass --resume to continue it or choose another --name.")
    if saved is not None:
        # The run's own settings win; only the number of epochs may be raised.
        epochs = iql.epochs
        critic_config = CriticConfig.from_dict(saved["critic_config"])
        iql = IQLConfig.from_dict({**saved["iql_config"], "epochs": epochs})

    train_set, val_set = ChunkDataset(chunk_file, TRAIN), ChunkDataset(chunk_file, VAL)
    info = train_set.info
    if len(train_set) == 0 or len(val_set) == 0:
        raise QGFError(
            f"{chunk_file} has {len(train_set)} training and {len(val_set)} validation chunks; both splits are needed "
            "(label more episodes, then re-run `qgf align`)."
        )
    chunk_sha = file_sha256(chunk_file)
    if saved is not None and saved["chunk_file_sha"] != chunk_sha:
        raise QGFError(f"{chunk_file} changed since run {run_dir.name!r} started (sha256 differs); start a new run with another --name.")

    accelerator = make_accelerator(device)
    members = _build_members(critic_config, iql, info, accelerator)
    curves: list[dict] = []
    best_epoch, best_loss, start_epoch = 0, float("inf"), 0
    _prepare(members, accelerator)
    torch.manual_seed(iql.seed)  # dropout draws
    if saved is not None:
        for m, state in zip(members, saved["members"], strict=True):
            _load_member_state(m, state)
        curves, best_epoch, best_loss, start_epoch = saved["curves"], saved["best_epoch"], saved["best_val_td_loss"], saved["epoch"]
        _set_rng_state(saved["rng"])
        if start_epoch >= iql.epochs:
            raise QGFError(f"Run {run_dir.name!r} has already finished {start_epoch} epochs; pass a larger --epochs to continue it.")
    for m in members:
        m.q.train(), m.v.train()

    rank, world = accelerator.process_index, accelerator.num_processes
    val_indices = list(range(rank, len(val_set), world))
    val_loader = _loader(val_set, val_indices, iql.batch_size, iql.num_workers)
    steps_per_member = -(-len(epoch_order(len(train_set), iql.seed, 0, rank, world)) // iql.batch_size)
    main = accelerator.is_main_process

    def member_tag(k: int) -> str:
        return f" member {k + 1}/{iql.members}" if iql.members > 1 else ""
    examples, train_seconds = 0, 0.0

    with progress(console) as bar:
        task = bar.add_task("train", total=max(iql.epochs - start_epoch, 0) * iql.members * steps_per_member, info="", visible=show_progress and main)
        for epoch in range(start_epoch + 1, iql.epochs + 1):
            started = time.perf_counter()
            sums = {"q_loss": 0.0, "v_loss": 0.0, "q_mean": 0.0}
            n_steps, epoch_examples = 0, 0
            for k, member in enumerate(members):
                indices = epoch_order(len(train_set), iql.seed + k, epoch, rank, world)
                for step, batch in enumerate(_loader(train_set, indices, iql.batch_size, iql.num_workers), start=1):
                    stats = iql_step(member, _to(batch, accelerator.device), iql)
                    for key in sums:
                        sums[key] += stats[key]
                    n_steps += 1
                    epoch_examples += len(batch["reward"]) * world
                    rate = epoch_examples / max(time.perf_counter() - started, 1e-9)
                    bar.update(
                        task,
                        advance=1,
                        info=f"epoch {epoch}/{iql.epochs}{member_tag(k)} step {step}/{steps_per_member} "
                        f"L_Q {stats['q_loss']:.4f} L_V {stats['v_loss']:.4f} {rate:.0f} ex/s",
                    )
            train_time = time.perf_counter() - started
            val_losses = [validation_td_loss(m, val_loader, iql.discount, accelerator) for m in members]
            val_loss = sum(val_losses) / len(val_losses)
            row = {
                "epoch": epoch,
                "train_q_loss": sums["q_loss"] / n_steps,
                "train_v_loss": sums["v_loss"] / n_steps,
                "val_td_loss": val_loss,
                "train_q_mean": sums["q_mean"] / n_steps,
                "examples_per_s": epoch_examples / train_time,
                "seconds": time.perf_counter() - started,
            }
            if len(members) > 1:
                row.update({f"val_td_loss_{k}": loss for k, loss in enumerate(val_losses)})
            curves.append(row)
            examples, train_seconds = examples + epoch_examples, train_seconds + train_time

            improved = val_loss < best_loss
            if improved:
                best_epoch, best_loss = epoch, val_loss
            if main:
                if improved:
                    save_critic(
                        critic_dir,
                        CriticEnsemble([m.online_q() for m in members]),
                        state_dim=info.state_dim,
                        action_dim=info.action_dim,
                        chunk_size=info.chunk_size,
                        token_shape=info.token_shape,
                        token_form=info.token_form,
                        policy=info.policy,
                        chunk_file=str(chunk_file),
                        chunk_file_sha=chunk_sha,
                        selected_epoch=best_epoch,
                        val_td_loss=best_loss,
                        train={**iql.to_dict(), "world_size": world},
                        extra={"val_td_loss_members": val_losses},
                    )
                write_curves(critic_dir, curves, best_epoch)
                _save_run_state(
                    run_dir,
                    {
                        "epoch": epoch,
                        "members": [_member_state(m) for m in members],
                        "rng": _rng_state(),
                        "curves": curves,
                        "best_epoch": best_epoch,
                        "best_val_td_loss": best_loss,
                        "critic_config": critic_config.to_dict(),
                        "iql_config": iql.to_dict(),
                        "chunk_file": str(chunk_file),
                        "chunk_file_sha": chunk_sha,
                    },
                )
            accelerator.wait_for_everyone()
            if main and console is not None and show_progress:
                console.print(
                    f"epoch {epoch}: L_Q {row['train_q_loss']:.5f}  L_V {row['train_v_loss']:.5f}  "
                    f"val TD {val_loss:.5f}{'  (best)' if improved else ''}  {row['examples_per_s']:.0f} ex/s"
                )
    train_set.close(), val_set.close()
    return TrainResult(
        critic_dir=critic_dir,
        run_dir=run_dir,
        selected_epoch=best_epoch,
        val_td_loss=best_loss,
        curves=curves,
        examples_per_s=examples / train_seconds if train_seconds else float("nan"),
    )
