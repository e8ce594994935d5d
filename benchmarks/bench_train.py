"""Critic training speed: IQL examples per second (chunk store read + one IQL step), paper-size critic.

For each visual-token shape (the tiny simulator policy's 128 x 64 and smolvla_base's 128 x 960) it
builds a synthetic chunk store (tests/chunk_store_factory.py), runs a few warm-up steps, then times
`--steps` IQL steps of the paper's critic (3 layers, width 256, 4 heads, batch 16) with the real
ChunkDataset loader, and extrapolates the time of one epoch over the paper's 7,970 training chunks
(extrapolated from the measured rate, not measured). Results: benchmarks/results/train.json.

    .venv/bin/python benchmarks/bench_train.py --steps 20
    .venv/bin/python benchmarks/bench_train.py --device cuda --steps 100
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from _common import environment, parser, read_result, set_threads, write_result

PAPER_TRAIN_CHUNKS = 7970


def measure(token_shape, steps: int, warmup: int, device: str, workdir: Path) -> dict:
    import torch

    from chunk_store_factory import make_chunk_store
    from qgf_core.chunks.dataset import ChunkDataset
    from qgf_core.chunks.schema import TRAIN
    from qgf_core.critic.configuration_critic import CriticConfig, IQLConfig
    from qgf_core.critic_training.trainer import _build_members, _loader, _prepare, _to, make_accelerator
    from qgf_core.critic_training.iql import iql_step

    store = make_chunk_store(
        workdir / f"bench-{token_shape[0]}x{token_shape[1]}.h5",
        episodes=6, frames_per_episode=100, replan_every=5, val_every=6, token_shape=token_shape,
    )
    dataset = ChunkDataset(store, TRAIN)
    iql = IQLConfig()
    accelerator = make_accelerator(device)
    member = _build_members(CriticConfig(), iql, dataset.info, accelerator)[0]
    _prepare([member], accelerator)
    member.q.train(), member.v.train()
    sync = torch.cuda.synchronize if accelerator.device.type == "cuda" else (lambda: None)

    def batches():
        epoch = 0
        while True:
            order = torch.randperm(len(dataset), generator=torch.Generator().manual_seed(epoch)).tolist()
            yield from _loader(dataset, order, iql.batch_size, 0)
            epoch += 1

    stream = batches()
    for _ in range(warmup):
        iql_step(member, _to(next(stream), accelerator.device), iql)
    sync()
    examples, started, cpu_started = 0, time.perf_counter(), time.process_time()
    load_seconds = 0.0
    for _ in range(steps):
        t0 = time.perf_counter()
        batch = _to(next(stream), accelerator.device)
        load_seconds += time.perf_counter() - t0
        iql_step(member, batch, iql)
        examples += len(batch["reward"])
    sync()
    elapsed = time.perf_counter() - started
    cpu_seconds = time.process_time() - cpu_started  # all threads of this process; less sensitive to other load
    dataset.close()
    store.unlink()
    rate = examples / elapsed
    return {
        "token_shape": list(token_shape),
        "steps": steps,
        "batch_size": iql.batch_size,
        "examples_per_s": round(rate, 2),
        "step_ms": round(1000 * elapsed / steps, 1),
        "examples_per_cpu_s": round(examples / cpu_seconds, 2),
        "cpu_utilisation": round(cpu_seconds / elapsed, 2),
        "data_loading_share": round(load_seconds / elapsed, 3),
        "epoch_s_7970_chunks_extrapolated": round(PAPER_TRAIN_CHUNKS / rate, 1),
    }


def main() -> None:
    ap = parser(__doc__, "train", threads=None, device="cpu")
    ap.add_argument("--steps", type=int, default=20, help="timed IQL steps per token shape")
    ap.add_argument("--warmup", type=int, default=3, help="untimed steps first (allocator, first-call imports)")
    args = ap.parse_args()

    import torch  # noqa: F401  (environment() reports its version and threads)

    set_threads(args.threads)
    env_before = environment(args.device)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for token_shape in [(128, 64), (128, 960)]:
            row = measure(token_shape, args.steps, args.warmup, args.device, Path(tmp))
            results.append(row)
            print(
                f"tokens {token_shape[0]}x{token_shape[1]:<4}  {row['examples_per_s']:8.1f} examples/s  "
                f"{row['step_ms']:7.1f} ms/step  {row['examples_per_cpu_s']:.1f} examples/CPU-s  data {100 * row['data_loading_share']:.0f}%  "
                f"epoch of {PAPER_TRAIN_CHUNKS} chunks ~ {row['epoch_s_7970_chunks_extrapolated']:.0f} s (extrapolated)"
            )
    report = {
        "benchmark": "bench_train",
        "critic": "paper size: 3 layers, width 256, 4 heads, dropout 0.1; one IQL step = Q, Qbar, V(s), V(s') forwards, Q and V backwards",
        "device": args.device,
        "environment": env_before,
        "note": "epoch_s_7970_chunks_extrapolated = 7970 / examples_per_s (not measured); the machine is shared, see environment.load_average (taken before the runs); examples_per_cpu_s divides by this process's CPU time",
        "results": results,
    }
    existing = read_result(args.out)  # one run per device is kept
    runs = existing.get("runs", []) if isinstance(existing, dict) else []
    runs = [r for r in runs if r.get("device") != args.device] + [report]
    write_result(args.out, {"runs": runs})


if __name__ == "__main__":
    main()
