"""Ship a trained critic with the package (qgf_core/assets/critic), beside the shipped base policy.

    .venv/bin/python scripts/ship_critic.py data/campaign/critics/critic --command "scripts/campaign.sh data/campaign" \
        --data "400 frozen-policy rollouts, seeds 0-399, 8 noise draws per scene"

Copies the weights, config.json, curves and quality files, records where the critic came from in
provenance.json (command, data, seeds, git commit, chunk-store sha), and checks that the critic belongs
to the shipped base policy (by fingerprint), so `--critic shipped` and `qgf serve` load it on any machine.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
from datetime import datetime, timezone
from pathlib import Path

from qgf_core.critic.artifact import read_critic_config
from qgf_core.files import write_json_atomic
from qgf_core.paths import shipped_critic_dir
from qgf_core.policy.loading import fingerprint, shipped_policy_dir

FILES = ("model.safetensors", "config.json", "curves.csv", "curves.png", "quality.json", "quality.png")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("critic", type=Path, help="critic directory written by `qgf train`")
    ap.add_argument("--command", required=True, help="the command(s) that produced it")
    ap.add_argument("--data", required=True, help="what it was trained on (sessions, episodes, seeds)")
    args = ap.parse_args()

    config = read_critic_config(args.critic)
    shipped_fp = fingerprint(shipped_policy_dir() / "model.safetensors")
    if config["policy"].get("fingerprint") != shipped_fp:
        raise SystemExit(f"{args.critic} belongs to policy {config['policy']} (not the shipped base policy {shipped_fp}); refusing to ship it.")
    if config.get("finished") is False:
        raise SystemExit(f"{args.critic} has not finished training; refusing to ship it.")
    out = shipped_critic_dir()
    out.mkdir(parents=True, exist_ok=True)
    for name in FILES:
        if (args.critic / name).exists():
            shutil.copyfile(args.critic / name, out / name)
    shipped = json.loads((out / "config.json").read_text())
    # The policy is the package's own base policy on every machine: no absolute path of this one.
    shipped["policy"] = {**shipped["policy"], "path": None, "name": "qgf-base-policy"}
    shipped["chunk_file"] = Path(shipped.get("chunk_file", "")).name
    write_json_atomic(out / "config.json", shipped)
    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True).stdout.strip())
    write_json_atomic(out / "provenance.json", {
        "format": "qgf-critic-provenance", "version": 1,
        "source": str(args.critic), "command": args.command, "data": args.data,
        "chunk_file_sha": config.get("chunk_file_sha"), "git_commit": commit, "git_dirty": dirty,
        "shipped_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    })
    size = sum((out / n).stat().st_size for n in FILES if (out / n).exists())
    print(f"Shipped {args.critic} -> {out} ({size / 1e6:.1f} MB)")


if __name__ == "__main__":
    main()
