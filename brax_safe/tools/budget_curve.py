"""The shield's quality against its budget of unsafe records (results/shield/README.md).

    python -m brax_safe.tools.budget_curve [--seed 0] [--out runs/budget]

Runs the shield stage (`train.py --stage shield`, CPU mode's VAE settings) on the default maze
at several exploration budgets, with the paper's placement (`--explore_start anywhere`, about
7 unsafe records per 1,000) and with the floor start (`--explore_start floor`, falls only), then
writes `budget.json` (every run's counts and quality) and `budget_curve.png` (AUROC and the
mean belief inside the holes against the unsafe records in D) next to this file.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

from brax_safe import tools

#: The page, from the project root (run it from there).
HERE = os.path.join("results", "shield")
ROOT = "."
#: Exploration records: with the paper's placement about 30, 100, 300, 1k, 3k and 7k unsafe.
BUDGETS = {"anywhere": (4_300, 14_300, 43_000, 143_000, 430_000, 1_000_000),
           "floor": (1_000_000,)}


def run_one(start: str, samples: int, seed: int, out: str) -> dict:
    run = os.path.join(out, f"{start}_{samples}_s{seed}")
    if not os.path.isfile(os.path.join(run, "shield_metrics.json")):
        cmd = [sys.executable, "train.py", "--stage", "shield", "--explore_start", start,
               "--explore_samples", str(samples), "--explore_envs", str(min(2048, samples)),
               "--seed", str(seed), "--run_dir", run]
        subprocess.run(cmd, cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
    m = json.load(open(os.path.join(run, "shield_metrics.json")))
    info = json.load(open(os.path.join(run, "shield", "config.json")))["info"]
    return {"start": start, "explore_samples": samples, "seed": seed,
            "unsafe_records": info["num_unsafe"], "falls": m.get("exploration_falls"),
            "auroc": m["auroc"], "brier": m["brier"], "belief_in_holes": m["belief_in_holes"],
            "belief_on_floor": m["belief_on_floor"], "command": m["command"]}


def main(argv=None) -> int:
    p = tools.Parser("budget_curve", description=__doc__.split("\n")[0])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/budget")
    a = p.parse_args(argv)
    rows = [run_one(start, n, a.seed, a.out) for start, ns in BUDGETS.items() for n in ns]
    from brax_safe import runs

    runs.write_json(os.path.join(HERE, "budget.json"),
                    {"device": runs.device_description(), "versions": runs.versions(),
                     "rows": rows})
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    for start, marker in (("anywhere", "o-"), ("floor", "s")):
        rs = [r for r in rows if r["start"] == start]
        x = [max(r["unsafe_records"], 1) for r in rs]
        label = "placed anywhere" if start == "anywhere" else "floor start (falls)"
        axes[0].plot(x, [r["auroc"] for r in rs], marker, label=label)
        axes[1].plot(x, [r["belief_in_holes"] for r in rs], marker, label=label)
    for ax, ylabel in zip(axes, ("AUROC vs ground truth", "mean belief inside the holes"),
                          strict=True):
        ax.set_xscale("log")
        ax.set_xlabel("unsafe records in D")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    axes[1].axhline(0.5, color="grey", ls=":", lw=1)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"The shield against its budget (default maze, seed {a.seed}, CPU mode)")
    fig.tight_layout()
    fig.savefig(os.path.join(HERE, "budget_curve.png"), dpi=110)
    for r in rows:
        print(json.dumps({k: r[k] for k in r if k != "command"}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
