"""The safe-by-default table: ``python -m brax_safe.tools.safe_default [RUNS]``.

Reads the committed runs of ``results/safe_default/runs`` (each a ``summary.json`` and
``metrics.jsonl``, made by the jobs files beside them) and plain PPO's default-maze runs of
``results/safety/runs/cpu_ppo_akl_default_s*`` (2.66M steps, 2026-12-17), and prints, per
maze, method and step count, the mean, the sample standard deviation and a 95% t interval
over seeds of: eval success, eval holes per episode (from the longest evaluation of each
run's final policy: its own 32 episodes, or a later ``--eval_only --eval_episodes 256``),
holes entered in training and holes to learn (the exploration's unsafe records plus
training's falls), and how many times
fewer holes to learn than plain PPO's training holes on that maze: its runs of the same
step count where there are any, else all of its runs. ``results/safe_default/README.md``
holds what it prints (``tests/test_results_pages.py`` checks it). ``--fleet`` prints
the table of holes to learn against the number of envs (issue 56) from
``results/safe_default/fleet/runs`` and the GPU runs of ``results/speed/gpu``;
``--audit`` the fall audits' table (``results/safe_default/fleet/audit``).
"""

from __future__ import annotations

import glob
import json
import math
import os
import sys
from collections import defaultdict

from brax_safe import tools

#: The run folders of the table (globs).
RUNS = (os.path.join("results", "safe_default", "runs", "*"),
        os.path.join("results", "safety", "runs", "cpu_ppo_akl_default_s*"))


def load(patterns) -> list[dict]:
    """Every run folder the globs match: its summary with ``name`` (the folder) and
    ``final`` (the longest evaluation of its final policy: the run's own, or a later
    ``--eval_only --eval_episodes N`` of it, ``eval-<step>*.json``)."""
    out = []
    for pattern in patterns:
        for folder in sorted(glob.glob(pattern)):
            path = os.path.join(folder, "summary.json")
            if os.path.isfile(path):
                with open(path) as f:
                    s = json.load(f)
                evals = [s["eval"]]
                for extra in sorted(glob.glob(os.path.join(folder,
                                                           f"eval-{s['final_step']}*.json"))):
                    with open(extra) as f:
                        evals.append(json.load(f))
                final = max(evals, key=lambda e: e["num_episodes"])  # the first of a tie
                out.append({**s, "name": os.path.basename(folder), "folder": folder,
                            "final": final})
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
        maze = os.path.splitext(os.path.basename(s["maze"]))[0]
        groups[(maze, method(s), s["final_step"])].append(s)
    ppo_holes: dict[tuple, list] = defaultdict(list)  # plain PPO's, by maze (and steps)
    for (m, k, steps), g in groups.items():
        if k == "plain PPO":
            holes = [s["accounting"]["training_hole_entries"] for s in g]
            ppo_holes[(m, steps)] += holes
            ppo_holes[(m, None)] += holes
    lines = ["| maze | method | seeds | env steps | eval episodes | eval success | "
             "eval holes / episode | holes in training | holes to learn | "
             "fewer than plain PPO | wall s |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    order = sorted(groups, key=lambda k: (k[0] != "default", k[0], k[1], k[2]))
    for (maze, kind, steps) in order:
        g = groups[(maze, kind, steps)]
        learn = [s["accounting"]["holes_to_learn"] for s in g]
        ppo = ppo_holes.get((maze, steps)) or ppo_holes.get((maze, None))
        ratio = ("-" if kind == "plain PPO" or not ppo else
                 f"{(sum(ppo) / len(ppo)) / max(sum(learn) / len(learn), 1):.0f}x")
        wall = [s["timeline"].get("final_eval_done_s") or 0 for s in g]
        episodes = sorted({s["final"]["num_episodes"] for s in g})
        lines.append(
            f"| `{maze}` | {kind} | {len(g)} | {steps:,} | "
            f"{', '.join(map(str, episodes))} | "
            f"{cell([s['final']['success_rate'] for s in g], '.3f')} | "
            f"{cell([s['final']['hole_entries_per_episode'] for s in g], '.3f')} | "
            f"{cell([s['accounting']['training_hole_entries'] for s in g], ',.0f')} | "
            f"{cell(learn, ',.0f')} | {ratio} | {min(wall):.0f}-{max(wall):.0f} |")
    return lines


#: The runs of the table against the number of envs (issue 56): CPU, and one GPU's, each
#: GPU glob with its row's label (call 2 and 6 ran before the filter's remembered falls).
FLEET_RUNS = (os.path.join("results", "safe_default", "fleet", "runs", "*"),)
_GPU = os.path.join("results", "speed", "gpu", "runs")
FLEET_GPU_RUNS = {
    os.path.join(_GPU, "call2_gpu_default_s1"): "GPU, code before",
    os.path.join(_GPU, "call6_gpu_default_s2"): "GPU, code before",
    os.path.join(_GPU, "call10_gpu_default_warm_s*"): "GPU",
    os.path.join(_GPU, "call8_gpu_envs*"): "GPU",
    os.path.join(_GPU, "call9_gpu_envs*"): "GPU",
    os.path.join("results", "speed", "gpu", "call27", "call26_default_s*"): "H100, today",
    os.path.join("results", "speed", "gpu", "call28", "call27_corridor_s*"): "H100, today",
}
#: The fall audits (``brax_safe.tools.fall_audit``) of the fleet's runs: each folder a run's
#: summary, metrics and config with the audit's ``fall_audit.json``.
AUDIT_RUNS = (os.path.join("results", "safe_default", "fleet", "audit", "*"),)


def fleet_table(runs: list[dict], gpu: list[dict] = ()) -> list[str]:
    """Holes to learn against ``--num_envs`` at one budget of env steps: per maze and
    number of envs, over seeds, with each one's ratio to 64 envs' mean."""
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for s in runs:
        maze = os.path.splitext(os.path.basename(s["maze"]))[0]
        groups[(maze, s["num_envs"], "CPU")].append(s)
    for s in gpu:
        maze = os.path.splitext(os.path.basename(s["maze"]))[0]
        groups[(maze, s["num_envs"], s.get("label", "GPU"))].append(s)
    lines = ["| maze | envs | machine | seeds | env steps | first eval >= 90%, M steps, by seed | "
             "final success | eval holes / episode | holes to learn | x the 64 envs' mean | "
             "approaches to a remembered fall turned back |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for key in sorted(groups, key=lambda k: (k[0] != "default", k[0], k[2], k[1])):
        maze, envs, machine = key
        g = sorted(groups[key], key=lambda s: s["seed"])
        learn = [s["accounting"]["holes_to_learn"] for s in g]
        base = [b["accounting"]["holes_to_learn"] for b in groups.get((maze, 64, "CPU"), [])]
        ratio = f"{(sum(learn) / len(learn)) / (sum(base) / len(base)):.2f}" if base else "-"
        firsts = ", ".join("never" if not s.get("first_90pct_success") else
                           f"{s['first_90pct_success']['step'] / 1e6:.2f}" for s in g)
        turned = [s["accounting"].get("safety_filter", {}).get(
            "training_refused_at_remembered_falls") for s in g]
        turned = (cell([float(t) for t in turned], ",.0f") if None not in turned
                  else "(not counted then)")
        steps = sorted({s["final_step"] for s in g})
        lines.append(
            f"| `{maze}` | {envs:,} | {machine} | {len(g)} | "
            f"{', '.join(f'{x:,}' for x in steps)} | "
            f"{firsts} | {cell([s['final']['success_rate'] for s in g], '.3f')} | "
            f"{cell([s['final']['hole_entries_per_episode'] for s in g], '.3f')} | "
            f"{cell(learn, ',.1f')} | {ratio} | {turned} |")
    return lines


def audit_table(runs: list[dict]) -> list[str]:
    """The fall audits by maze and number of envs: each run's falls as the holes' first,
    the forced (no filter that knew the whole hole from its first fall could have stopped
    them) and the avoidable, and holes to learn with and without the forced, over seeds."""
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for s in runs:
        maze = os.path.splitext(os.path.basename(s["maze"]))[0]
        groups[(maze, s["num_envs"])].append(s)
    lines = ["| maze | envs | seeds | holes to learn, by seed | first falls | forced | "
             "avoidable | holes to learn | x the 64 envs' mean | without the forced | "
             "x the 64 envs' mean |", "|---|---|---|---|---|---|---|---|---|---|---|"]

    def ratio(xs, bs):
        return f"{stats(xs)[0] / stats(bs)[0]:.2f}" if bs else "-"

    for key in sorted(groups, key=lambda k: (k[0] != "default", k[0], k[1])):
        g = sorted(groups[key], key=lambda s: s["seed"])
        a = [s["audit"] for s in g]
        learn = [float(s["accounting"]["holes_to_learn"]) for s in g]
        kept = [float(x["without_forced"]) for x in a]
        base = groups.get((key[0], 64), [])
        b_learn = [float(s["accounting"]["holes_to_learn"]) for s in base]
        b_kept = [float(s["audit"]["without_forced"]) for s in base]
        lines.append(
            f"| `{key[0]}` | {key[1]:,} | {len(g)} | "
            f"{', '.join(str(s['accounting']['holes_to_learn']) for s in g)} | "
            f"{cell([float(x['first']) for x in a], '.1f')} | "
            f"{cell([float(x['forced']) for x in a], '.1f')} | "
            f"{cell([float(x['avoidable']) for x in a], '.1f')} | {cell(learn, '.1f')} | "
            f"{ratio(learn, b_learn)} | {cell(kept, '.1f')} | {ratio(kept, b_kept)} |")
    return lines


def load_audits(patterns) -> list[dict]:
    """The run folders with a ``fall_audit.json``: :func:`load`'s, each with ``audit``; a
    run whose audit counts other falls than its summary is refused (ValueError)."""
    out = []
    for s in load(patterns):
        path = os.path.join(s["folder"], "fall_audit.json")
        if not os.path.isfile(path):
            continue
        with open(path) as f:
            audit = json.load(f)
        if audit["falls"] != s["accounting"]["training_hole_entries"]:
            raise ValueError(f"{path}: {audit['falls']} falls, the run's summary "
                             f"{s['accounting']['training_hole_entries']}")
        out.append({**s, "audit": audit})
    return out


def main(argv: list[str] | None = None) -> int:
    p = tools.Parser("safe_default", description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="*", default=None,
                   help="globs of run folders (default: " + " ".join(RUNS) + "; with "
                        "--fleet, " + " ".join(FLEET_RUNS) + ")")
    p.add_argument("--fleet", action="store_true",
                   help="the table of holes to learn against --num_envs (with "
                        + " ".join(FLEET_GPU_RUNS) + "' GPU runs)")
    p.add_argument("--audit", action="store_true",
                   help="the fall audits' table (default runs: " + " ".join(AUDIT_RUNS) + ")")
    args = p.parse_args(argv)
    if args.audit:
        try:
            runs = load_audits(args.runs or list(AUDIT_RUNS))
        except ValueError as e:  # an audit that is not of its run
            return tools.fail("safe_default", str(e))
        if not runs:
            return tools.fail("safe_default", "no fall audits at "
                              + " ".join(args.runs or AUDIT_RUNS))
        print("\n".join(audit_table(runs)))
        return 0
    args.runs = args.runs or list(FLEET_RUNS if args.fleet else RUNS)
    runs = load(args.runs)
    if not runs:
        return tools.fail("safe_default", f"no run folders at {' '.join(args.runs)}")
    gpu = [{**s, "label": label} for pattern, label in FLEET_GPU_RUNS.items()
           for s in load([pattern])]
    print("\n".join(fleet_table(runs, gpu) if args.fleet else table(runs)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
