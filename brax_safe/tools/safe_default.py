"""The safe-by-default table: ``python -m brax_safe.tools.safe_default [RUNS]``.

Reads the committed runs of ``results/safe_default/runs`` (each a ``summary.json`` and
``metrics.jsonl``, made by the jobs files beside them) and prints, per maze and method,
the mean, the sample standard deviation and a 95% t interval over seeds of: eval success,
eval holes per episode, holes entered in training and holes to learn (the exploration's
unsafe records plus training's falls), and how many times fewer holes to learn than plain
PPO's training holes at the same steps. ``results/safe_default/README.md`` holds what it
prints (``tests/test_results_pages.py`` checks it).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections import defaultdict

RUNS = os.path.join("results", "safe_default", "runs")


def load(root: str) -> list[dict]:
    """Every run under ``root``: its summary with ``name`` (the folder)."""
    out = []
    for name in sorted(os.listdir(root)):
        path = os.path.join(root, name, "summary.json")
        if os.path.isfile(path):
            with open(path) as f:
                out.append({**json.load(f), "name": name})
    return out


def method(s: dict) -> str:
    if s["shaping"] == "none":
        return "plain PPO"
    online = "online_shield" in s["accounting"]
    return ("online shield + filter" if online and s["safety_filter"] != "none"
            else s["shaping"])


def stats(values: list[float]) -> tuple[float, float, float]:
    """``(mean, sample sd, half-width of the 95% t interval)``; sd and interval 0 for one."""
    from scipy import stats as st

    n = len(values)
    mean = sum(values) / n
    if n < 2:
        return mean, 0.0, 0.0
    sd = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1))
    return mean, sd, float(st.t.ppf(0.975, n - 1)) * sd / math.sqrt(n)


def cell(values: list[float], fmt: str) -> str:
    mean, sd, half = stats(values)
    if len(values) < 2:
        return format(mean, fmt)
    return f"{mean:{fmt}} ± {sd:{fmt}} [{mean - half:{fmt}}, {mean + half:{fmt}}]"


def table(runs: list[dict]) -> list[str]:
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for s in runs:
        groups[(os.path.splitext(os.path.basename(s["maze"]))[0], method(s))].append(s)
    ppo_holes = {m: [s["accounting"]["training_hole_entries"] for s in g]
                 for (m, k), g in groups.items() if k == "plain PPO"}
    lines = ["| maze | method | seeds | env steps | eval success | eval holes / episode | "
             "holes in training | holes to learn | fewer than plain PPO | wall s |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for (maze, kind) in sorted(groups, key=lambda k: (k[0] != "default", k[0], k[1])):
        g = groups[(maze, kind)]
        learn = [s["accounting"]["holes_to_learn"] for s in g]
        ppo = ppo_holes.get(maze)
        ratio = ("-" if kind == "plain PPO" or not ppo else
                 f"{(sum(ppo) / len(ppo)) / max(sum(learn) / len(learn), 1):.0f}x")
        wall = [s["timeline"].get("final_eval_done_s") or 0 for s in g]
        lines.append(
            f"| `{maze}` | {kind} | {len(g)} | {g[0]['final_step']:,} | "
            f"{cell([s['eval']['success_rate'] for s in g], '.2f')} | "
            f"{cell([s['eval']['hole_entries_per_episode'] for s in g], '.2f')} | "
            f"{cell([s['accounting']['training_hole_entries'] for s in g], ',.0f')} | "
            f"{cell(learn, ',.0f')} | {ratio} | {min(wall):.0f}-{max(wall):.0f} |")
    return lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m brax_safe.tools.safe_default",
                                description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="?", default=RUNS, help=f"the run folders (default {RUNS})")
    args = p.parse_args(argv)
    if not os.path.isdir(args.runs):
        print(f"safe_default: error: no run folders at {args.runs}", file=sys.stderr)
        return 2
    print("\n".join(table(load(args.runs))))
    return 0


if __name__ == "__main__":
    sys.exit(main())
