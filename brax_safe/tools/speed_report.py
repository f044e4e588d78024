"""The fleet's tables (issue 55): ``python -m brax_safe.tools.speed_report``.

Reads the committed runs of ``results/speed`` (each a ``summary.json`` and ``metrics.jsonl``)
and prints three tables: the CPU runs at the GPU's settings in env steps (``runs/fleet_*``,
grouped by maze and settings: the first periodic eval at or above 90%, the final eval's
success, holes and filter rate, holes to learn; mean, sample sd and a 95% t interval over
seeds, and each criterion of the issue), each GPU run's timeline (``gpu/runs/*``), and CPU
mode's own runs (``cpu_mode/*``: env steps/s against plain PPO's).
``results/speed/README.md`` holds what it prints (``tests/test_results_pages.py`` checks it).
"""

from __future__ import annotations

import glob
import json
import os
import re
import sys
from collections import defaultdict

from brax_safe import curriculum, tools
from brax_safe.runs import RunDir
from brax_safe.tools.safe_default import cell

ROOT = os.path.join("results", "speed")
#: The CPU runs at the GPU's settings, and the GPU runs.
CPU_RUNS = os.path.join(ROOT, "runs", "*")
GPU_RUNS = os.path.join(ROOT, "gpu", "runs", "*")
#: CPU mode's own runs (64 envs), each alone on the VM: its speed against plain PPO's.
CPU_MODE_RUNS = os.path.join(ROOT, "cpu_mode", "*")
#: The README's other GPU rows (plain PPO, PPO-Lagrangian, the paper's setting), run 8 side
#: by side on one GPU: what they learnt counts, not their wall times; and the default's
#: runs at today's defaults, one at a time (calls 21 and 30).
GPU_ROWS = [os.path.join(ROOT, "gpu", "rows", "*"), os.path.join(ROOT, "gpu", "call21", "*"),
            os.path.join(ROOT, "gpu", "call30", "*")]
#: Pairs of runs of one command and seed (``<name>_a_s<seed>``, ``<name>_b_s<seed>``): does
#: a GPU run repeat to the bit?
GPU_REPEAT = os.path.join(ROOT, "gpu", "repeat", "*")
#: The README's GPU command's settings: 2048 envs, the default maze, 6.14M steps.
README_GPU = {"num_envs": 2048, "maze": "default", "final_step": 6_144_000,
              "iteration": 256 * 8 * 10}
#: Runs at those settings from before the GPU defaults (commit 10cf3c6): call 1 ran commit
#: 23a361e with the settings as flags, an earlier code.
BEFORE_GPU_DEFAULTS = "call1_"
#: The issue's bars: the first eval at or above 90% within this many env steps; final
#: success at least this.
FIRST_90_BY = 4_000_000
FINAL_AT_LEAST = 0.98


def load(pattern: str | list[str]) -> list[dict]:
    """Each run folder's summary (of a glob, or of several), with ``name`` and ``config``
    (its config.json; None for a GPU run whose config did not come back, which only the
    timeline table can show)."""
    out = []
    def natural(folder):  # call2_... before call10_...
        return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", folder)]

    patterns = [pattern] if isinstance(pattern, str) else pattern
    for folder in sorted({f for p in patterns for f in glob.glob(p)}, key=natural):
        path = os.path.join(folder, "summary.json")
        if not os.path.isfile(path):
            continue
        with open(path) as f:
            s = json.load(f)
        config = None
        if os.path.isfile(os.path.join(folder, "config.json")):
            with open(os.path.join(folder, "config.json")) as f:
                config = json.load(f)["config"]
        out.append({**s, "name": os.path.basename(folder), "config": config})
    return out


def first_90(s: dict) -> int | None:
    """The env step of the first periodic eval at or above 90% success, or None."""
    hit = s.get("first_90pct_success")
    return None if hit is None else int(hit["step"])


def settings(s: dict) -> str:
    """What sets a run apart: its maze, envs, PPO iteration and, where given, a penalty or
    another refit rule."""
    maze = os.path.splitext(os.path.basename(s["maze"]))[0]
    c = s["config"]
    p = c["ppo"]
    it = p["batch_size"] * p["num_minibatches"] * p["unroll_length"]
    extra = []
    if c["filter"].get("intervention_penalty"):
        extra.append(f"penalty {c['filter']['intervention_penalty']:g}")
    idle = c["shield"].get("shield_refit_idle", 1)
    if idle != 1:
        extra.append(f"idle refit every {idle}")
    if c["shaping"]["shaping"] == "none":
        extra.append("plain PPO")
    elif c["shield"].get("shield_refit_steps", 200) != 200:
        extra.append(f"{c['shield']['shield_refit_steps']} Adam steps a refit")
    idle_steps = c["shield"].get("shield_refit_idle_steps")
    if c["shaping"]["shaping"] != "none" and idle_steps is not None and idle_steps < c[
            "shield"].get("shield_refit_steps", 200):
        extra.append(f"{idle_steps} Adam steps an idle refit")
    return (f"`{maze}`, {p['num_envs']} envs, {it:,} steps / iteration"
            + (f", {', '.join(extra)}" if extra else ""))


def by_settings(runs: list[dict]) -> dict[str, list[dict]]:
    """The runs grouped by :func:`settings`, each group in seed order."""
    groups: dict[str, list[dict]] = defaultdict(list)
    for s in runs:
        groups[settings(s)].append(s)
    return {k: sorted(g, key=lambda s: s["seed"]) for k, g in groups.items()}


def cpu_table(runs: list[dict]) -> list[str]:
    groups = by_settings(runs)
    lines = ["| settings | seeds | env steps | first eval >= 90%, M steps, by seed | "
             "final success (256 episodes) | eval holes / episode | eval filter rate | "
             "holes to learn | first 90% within 4M, every seed | final >= 0.98, every seed |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for key in sorted(groups, key=lambda k: ("corridor" in k, k)):
        g = groups[key]
        firsts = [first_90(s) for s in g]
        shown = ", ".join("never" if f is None else f"{f / 1e6:.2f}" for f in firsts)
        final = [s["eval"]["success_rate"] for s in g]
        lines.append(
            f"| {key} | {len(g)} | {g[0]['final_step']:,} | {shown} | {cell(final, '.3f')} | "
            f"{cell([s['eval']['hole_entries_per_episode'] for s in g], '.3f')} | "
            f"{cell([s['eval']['filter_rate'] or 0.0 for s in g], '.3f')} | "
            f"{cell([s['accounting']['holes_to_learn'] for s in g], '.1f')} | "
            f"{'yes' if all(f is not None and f <= FIRST_90_BY for f in firsts) else 'no'} | "
            f"{'yes' if all(v >= FINAL_AT_LEAST for v in final) else 'no'} |")
    return lines


def cpu_mode_table(runs: list[dict]) -> list[str]:
    """CPU mode's runs by settings: env steps/s (the median of Brax's training/sps), and
    what the run learnt."""
    groups = by_settings(runs)
    lines = ["| settings | seeds | env steps | env steps/s | first eval >= 90%, M steps, by "
             "seed | final success | eval holes / episode | holes to learn |",
             "|---|---|---|---|---|---|---|---|"]
    for key in sorted(groups):
        g = groups[key]
        firsts = ", ".join("never" if first_90(s) is None else f"{first_90(s) / 1e6:.2f}"
                           for s in g)
        lines.append(
            f"| {key} | {len(g)} | {g[0]['final_step']:,} | "
            f"{cell([s['training']['env_steps_per_s'] for s in g], ',.0f')} | {firsts} | "
            f"{cell([s['eval']['success_rate'] for s in g], '.3f')} | "
            f"{cell([s['eval']['hole_entries_per_episode'] for s in g], '.3f')} | "
            f"{cell([s['accounting']['holes_to_learn'] for s in g], '.1f')} |")
    return lines


def gpu_table(runs: list[dict]) -> list[str]:
    lines = ["| run | device | training programs from the cache | env steps | "
             "first eval >= 90%: s (M steps) | whole run s | setup s | shield s | "
             "Brax set-up s | epochs s | evals s | env steps/s | final success | holes to learn |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in runs:
        t = s["timeline"]
        parts = t.get("train_parts", {})
        train = t.get("compile", {}).get("by_stage", {}).get("train", {})
        cache = f"{train.get('cache_hits', 0)} of {train.get('programs', 0)}"
        hit = s.get("first_90pct_success")
        first = "never" if hit is None else f"{t['first_90pct_s']:.0f} ({hit['step'] / 1e6:.2f})"
        device = s.get("device", {})
        name = device.get("device_kind") if isinstance(device, dict) else device
        lines.append(
            f"| `{s['name']}` | {name} | {cache} | {s['final_step']:,} | {first} | "
            f"{t['final_eval_done_s']:.0f} | {t['setup_done_s']:.0f} | "
            f"{t['shield_done_s'] - t['setup_done_s']:.0f} | {parts.get('brax_setup_s', 0):.0f} | "
            f"{parts.get('epochs_s', 0):.0f} | {parts.get('evals_s', 0):.0f} | "
            f"{s['training']['env_steps_per_s']:,.0f} | {s['eval']['success_rate']:.3f} | "
            f"{s['accounting']['holes_to_learn']:,} |")
    return lines


def readme_method(s: dict) -> str | None:
    """The README results table's method of a run, or None for one it has no row for."""
    c = s["config"]
    shaping, shield, filt = (c["shaping"]["shaping"], c["shield"]["shield"],
                             c["filter"]["safety_filter"])
    if shaping == "none" and filt == "none":
        return "plain PPO"
    if shaping == "cost" and c["shaping"].get("cost_limit") is not None and filt == "none":
        return f"PPO-Lagrangian, d = {c['shaping']['cost_limit']:g}"
    if (shaping == "vae" and filt == "vae" and shield == "online"
            and curriculum.fleet(c["ppo"]["num_envs"])
            and c["shield"].get("shield_refit_idle_steps") is None):
        # A fleet's idle refits took every one of their 200 Adam steps until 2026-12-25.
        return ("APPO + online shield + filter, every refit of 200 Adam steps (the "
                "fleet's default until 2026-12-25)")
    if shaping == "vae" and filt == "vae":
        return {"online": "**APPO + online shield + filter**",
                "pretrained": "the paper's setting: a VAE pretrained on placed "
                              "exploration, + filter"}.get(shield)
    return None


def readme_gpu_table(runs: list[dict]) -> list[str]:
    """The README's GPU rows: the runs at :data:`README_GPU`'s settings by method, mean ±
    sample sd [95% t interval] over seeds (a run without its config.json has no row)."""
    groups: dict[str, list[dict]] = defaultdict(list)
    for s in runs:
        if s["config"] is None:
            continue
        p = s["config"]["ppo"]
        maze = os.path.splitext(os.path.basename(s["maze"]))[0]
        it = p["batch_size"] * p["num_minibatches"] * p["unroll_length"]
        if ((p["num_envs"], maze, s["final_step"], it) == tuple(README_GPU.values())
                and readme_method(s) is not None
                and not s["name"].startswith(BEFORE_GPU_DEFAULTS)):
            groups[readme_method(s)].append(s)
    lines = ["| method | seeds | runs | env steps | first eval >= 90%, M steps | eval success "
             "(256 episodes) | eval holes / episode | holes in training | holes to learn |",
             "|---|---|---|---|---|---|---|---|---|"]
    for key in sorted(groups, key=lambda k: (not k.startswith("**"), k)):
        g = sorted(groups[key], key=lambda s: s["seed"])
        firsts = [first_90(s) for s in g]
        lines.append(
            f"| {key} | {', '.join(str(s['seed']) for s in g)} | "
            f"{', '.join('`' + s['name'] + '`' for s in g)} | "
            f"{g[0]['final_step']:,} | "
            f"{', '.join('never' if f is None else f'{f / 1e6:.2f}' for f in firsts)} | "
            f"{cell([s['eval']['success_rate'] for s in g], '.3f')} | "
            f"{cell([s['eval']['hole_entries_per_episode'] for s in g], '.3f')} | "
            f"{cell([s['accounting']['training_hole_entries'] for s in g], ',.0f')} | "
            f"{cell([s['accounting']['holes_to_learn'] for s in g], ',.0f')} |")
    return lines


def _timing(key: str) -> bool:
    """Whether a metrics.jsonl key is a clock's reading (never the same twice)."""
    return any(t in key for t in ("wall", "sps", "SPS", "time", "seconds")) or key.endswith("_s")


def repeat_table(pattern: str) -> list[str]:
    """Each pair of runs of one command and seed: how many of the values logged at every
    eval, the final eval's and the accounting's (clocks left out) differ."""
    pairs: dict[str, list[str]] = defaultdict(list)
    for folder in sorted(glob.glob(pattern)):
        if os.path.isfile(os.path.join(folder, "summary.json")):
            pairs[re.sub(r"_[ab](_s\d+)$", r"\1", os.path.basename(folder))].append(folder)
    lines = ["| runs | values compared | values that differ | final success | holes to learn |",
             "|---|---|---|---|---|"]
    for a, b in (v for _, v in sorted(pairs.items()) if len(v) == 2):
        rows = []
        for folder in (a, b):
            with open(os.path.join(folder, "summary.json")) as f:
                s = json.load(f)
            flat = {(i, k): v for i, r in enumerate(RunDir(folder).history())
                    for k, v in r.items() if not _timing(k)}
            flat.update({("eval", k): v for k, v in s["eval"].items() if not _timing(k)})
            flat.update({("accounting", k): json.dumps(v, sort_keys=True)
                         for k, v in s["accounting"].items()})
            rows.append((flat, s))
        (fa, sa), (fb, _) = rows
        keys = set(fa) | set(fb)
        differ = sum(fa.get(k) != fb.get(k) for k in keys)
        lines.append(f"| `{os.path.basename(a)}`, `{os.path.basename(b)}` | {len(keys)} | "
                     f"{differ} | {sa['eval']['success_rate']:.3f} | "
                     f"{sa['accounting']['holes_to_learn']:,} |")
    return lines


def main(argv: list[str] | None = None) -> int:
    p = tools.Parser("speed_report", description=__doc__.splitlines()[0])
    p.add_argument("--cpu", default=CPU_RUNS, help=f"glob of the CPU runs ({CPU_RUNS})")
    p.add_argument("--gpu", default=GPU_RUNS, help=f"glob of the GPU runs ({GPU_RUNS})")
    p.add_argument("--cpu_mode", default=CPU_MODE_RUNS,
                   help=f"glob of CPU mode's runs ({CPU_MODE_RUNS})")
    p.add_argument("--gpu_rows", default=GPU_ROWS, nargs="+",
                   help=f"globs of the README's other GPU rows' runs ({' '.join(GPU_ROWS)})")
    args = p.parse_args(argv)
    cpu, gpu, mode = load(args.cpu), load(args.gpu), load(args.cpu_mode)
    rows = load(args.gpu_rows)
    repeat = repeat_table(GPU_REPEAT)
    if not cpu and not gpu and not mode:
        return tools.fail("speed_report", f"no run folders at {args.cpu} or {args.gpu}")
    if cpu:
        print("\n".join(cpu_table(cpu)))
    if gpu:
        print()
        print("\n".join(gpu_table(gpu)))
    if mode:
        print()
        print("\n".join(cpu_mode_table(mode)))
    if gpu or rows:
        print()
        print("\n".join(readme_gpu_table(gpu + rows)))
    if len(repeat) > 2:
        print()
        print("\n".join(repeat))
    return 0


if __name__ == "__main__":
    sys.exit(main())
