"""Where in the chunk the critic's guidance gradient sits: grad_a Q over the 50 actions and 8 action dims.

    .venv/bin/python scripts/gradient_where.py data/chunks-r1.h5 qgf_core/assets/critic data/critics/other --out where.json

On the validation chunks of a chunk store (frozen and guided episodes apart when the store has both), for each
critic: the median gradient norm (what the clip at 1 and beta scale), the share of the squared gradient in each
tenth of the chunk (actions 0-4, 5-9, ...) and in each action dim (7 joints + gripper), and the share of chunks
whose gradient the clip at norm 1 would shorten. Guidance sees a_hat = x_t - t v_t rather than a stored chunk;
a stored chunk is a_hat at t = 0, where the last flow steps guide.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from qgf_core.chunks.dataset import ChunkDataset, TransitionView
from qgf_core.chunks.schema import VAL
from qgf_core.chunks.store import open_store
from qgf_core.critic.artifact import load_critic


def gradients(critic, view, batch_size: int = 256) -> np.ndarray:
    out = []
    for start in range(0, len(view), batch_size):
        b = view.__getitems__(list(range(start, min(start + batch_size, len(view)))))
        a = b["actions"].clone().requires_grad_(True)
        q = critic(b["state"], b["tokens"], a)
        q = q.mean(dim=-1) if q.ndim == 2 else q
        (g,) = torch.autograd.grad(q.sum(), a)
        out.append(g.detach().numpy())
    return np.concatenate(out)


def summary(g: np.ndarray) -> dict:
    norm = np.sqrt((g ** 2).sum(axis=(1, 2)))
    sq = (g ** 2)
    total = sq.sum(axis=(1, 2), keepdims=True).clip(1e-30)
    share_t = (sq.sum(axis=2, keepdims=True) / total).squeeze(-1)  # (N, 50)
    share_d = (sq.sum(axis=1, keepdims=True) / total).squeeze(1)  # (N, 8)
    tenths = share_t.reshape(len(g), 10, -1).sum(axis=2).mean(axis=0)
    return {"chunks": len(g), "grad_norm_median": float(np.median(norm)), "grad_norm_p10": float(np.percentile(norm, 10)),
            "grad_norm_p90": float(np.percentile(norm, 90)), "clipped_share": float((norm > 1).mean()),
            "share_by_tenth_of_chunk": [round(float(x), 3) for x in tenths],
            "share_by_dim": [round(float(x), 3) for x in share_d.mean(axis=0)]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("chunks")
    ap.add_argument("critics", nargs="+")
    ap.add_argument("--out")
    args = ap.parse_args()
    torch.set_num_threads(1)
    ds = ChunkDataset(args.chunks, VAL)
    view = TransitionView(ds, 0.99)
    with open_store(args.chunks) as store:
        guided = store.episode_guided()[np.asarray(store.f["chunks/episode"][:])[ds.rows]]
    result = {}
    for path in args.critics:
        critic = load_critic(path)
        critic.eval()
        g = gradients(critic, view)
        result[path] = {"all": summary(g)}
        if guided.any() and (~guided).any():
            result[path] |= {"frozen": summary(g[~guided]), "guided": summary(g[guided])}
        print(path, json.dumps(result[path], indent=1))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
