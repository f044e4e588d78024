"""The paper's comparison as a grid of runs, and its report.

``python -m brax_safe.tools.experiments run`` trains every (maze, shaping, seed)
of a grid with ``train.py``'s own pipeline, one run folder each, and one
shield per maze shared by its APPO runs. ``report`` reads the finished run
folders back and writes ``results/paper/README.md`` and its figures: the table over seeds, the
learning curves, the paper's Figs. 1-3 and the alpha / cost-form table.

The grid is resumable: a run with a ``summary.json`` is skipped, one
without is continued with ``--resume``. Runs go one after another in this
process, so the runs of one variant share compiled programs through JAX's
persistent compilation cache (seeds are runtime values: the programs are the
same).
"""

from __future__ import annotations

import sys

if __name__ == "__main__":  # a run's entry point: jax's switches before jax (brax_safe.runtime)
    from brax_safe import runtime as _runtime

    _runtime.before_jax(sys.argv[1:])

import argparse
import json
import os
import shutil
import warnings

from brax_safe import cli, pipeline, runs, runtime, tools
from brax_safe.config import COST_FORMS, DEFAULT_MAX_COST, DEFAULTS, SHAPINGS, ConfigError
from envs.maze import SUITE

#: The report's order of the shapings: plain PPO, APPO, the oracle, the env's cost.
VARIANTS = ("none", "vae", "oracle", "cost")
assert set(VARIANTS) == set(SHAPINGS)
#: Names that stand for several mazes in --mazes.
MAZE_GROUPS = {"suite": SUITE}


class ExperimentError(Exception):
    """Bad input: one line on stderr, exit status 2."""


def run_name(maze: str, shaping: str, seed: int, cost_form: str | None = None,
             alpha: float | None = None, max_cost: float | None = None) -> str:
    """``default-vae-prob-a0.1-c1-s0``; plain PPO has no cost form, alpha or clip."""
    if shaping == "none":
        return f"{maze}-none-s{seed}"
    return f"{maze}-{shaping}-{cost_form}-a{alpha:g}-c{max_cost:g}-s{seed}"


def _train(argv: list[str], resume: bool = False) -> None:
    """One ``train.py`` run in this process, through the pipeline, recording its command."""
    import shlex

    command = "python train.py " + " ".join(shlex.quote(a) for a in argv)
    try:
        given, _ = cli.parse_flags(argv)
        if resume:
            cfg = runs.RunDir(given["run_dir"]).run_config()
        else:
            cfg = DEFAULTS.replace(**given)
        cfg, env = pipeline.prepare(cfg)
        pipeline.run(cfg, env, resume=resume, command=command)
    except cli.USAGE_ERRORS as e:
        raise ExperimentError(f"{command}: {e}") from None


def _shield_flags(extra: list[str]) -> list[str]:
    """The exploration and shield flags among train.py flags (with their values)."""
    out, keep = [], False
    for a in extra:
        if a.startswith("--"):
            name = a[2:].split("=")[0]
            keep = name.startswith(("shield_", "explore_", "metric_", "hole_radius"))
        if keep:
            out.append(a)
    return out


def grid_runs(args) -> list[dict]:
    """Every run of the grid, in the order they are trained (seed last)."""
    out = []
    for maze in args.mazes:
        for shaping in args.shaping:
            forms = [None] if shaping == "none" else args.cost_forms
            alphas = [None] if shaping == "none" else args.alphas
            for form in forms:
                caps = [None] if shaping == "none" else sorted(
                    {DEFAULT_MAX_COST[form] if c is None else c for c in args.max_costs})
                for alpha in alphas:
                    for cap in caps:
                        for seed in args.seeds:
                            out.append({"maze": maze, "shaping": shaping, "seed": seed,
                                        "cost_form": form, "alpha": alpha, "max_cost": cap,
                                        "name": run_name(maze, shaping, seed, form, alpha,
                                                         cap)})
    return out


def cmd_run(args, extra: list[str]) -> None:
    from envs import maze as maze_lib

    args.mazes = [n for m in args.mazes for n in MAZE_GROUPS.get(m, (m,))]
    for m in args.mazes:
        try:
            maze_lib.load_maze(m)
        except (maze_lib.MazeError, OSError, ValueError) as e:
            raise ExperimentError(f"--mazes: {e}") from None
    if any(a < 0 for a in args.alphas):
        raise ExperimentError("--alphas must be >= 0")
    if any(c is not None and not c > 0 for c in args.max_costs):
        raise ExperimentError("--max_costs must be > 0")
    os.makedirs(args.out, exist_ok=True)
    todo = grid_runs(args)
    record = {"command": "python -m brax_safe.tools.experiments " + " ".join(sys.argv[1:]),
              "train_flags": extra, "runs": [r["name"] for r in todo]}
    with open(os.path.join(args.out, f"grid-{len(os.listdir(args.out))}.json"), "w") as f:
        json.dump(record, f, indent=2)
    for i, r in enumerate(todo):
        run_dir = os.path.join(args.out, r["name"])
        folder = runs.RunDir(run_dir)
        if folder.is_finished():
            print(f"[{i + 1}/{len(todo)}] {r['name']}: done, skipped")
            continue
        if folder.has_config():
            print(f"[{i + 1}/{len(todo)}] {r['name']}: continuing", flush=True)
            _train(["--run_dir", run_dir], resume=True)
            continue
        if os.path.exists(run_dir):
            shutil.rmtree(run_dir)  # a folder a kill left before its config.json
        argv = ["--maze", r["maze"], "--shaping", r["shaping"], "--seed", str(r["seed"]),
                "--run_dir", run_dir, *extra]
        if r["shaping"] != "none":
            argv += ["--cost_form", r["cost_form"], "--alpha", f"{r['alpha']:g}",
                     "--max_cost", f"{r['max_cost']:g}"]
        if not any(a.split("=")[0] == "--safety_filter" for a in extra):
            # The grid compares the shapings themselves: no filter, unless the train flags
            # ask for one (train.py's default filters APPO's runs).
            argv += ["--safety_filter", "none"]
        if r["shaping"] == "vae":
            shield = os.path.join(args.out, f"shield-{r['maze']}")
            if not runs.RunDir(shield).has_shield():
                if os.path.exists(shield):
                    shutil.rmtree(shield)
                print(f"training the shield of maze {r['maze']} into {shield}", flush=True)
                _train(["--stage", "shield", "--maze", r["maze"], "--run_dir", shield,
                        *_shield_flags(extra)])
            argv += ["--shield_path", shield]
        print(f"[{i + 1}/{len(todo)}] {r['name']}", flush=True)
        _train(argv)


# -- report ------------------------------------------------------------------------------


def _read_run(run_dir: str, name: str | None = None) -> dict | None:
    """A finished run's summary and eval history (resume-superseded, torn lines skipped)."""
    folder = runs.RunDir(run_dir)
    if not folder.is_finished():
        return None
    return {"dir": folder.path, "name": name or os.path.basename(folder.path),
            "summary": runs.read_json(folder.summary), "history": folder.history(),
            "files": folder}


def find_runs(root: str) -> list[dict]:
    """Every finished run under ``root`` (a folder with a summary.json, at any depth), named
    by its path below ``root`` with ``/`` read as ``__``, in name order."""
    found = []
    for here, dirs, files in os.walk(root):
        dirs.sort()
        if "summary.json" in files:
            rel = os.path.relpath(here, root)
            run = _read_run(here, rel.replace(os.sep, "__"))
            if run is not None:
                found.append(run)
            dirs[:] = []  # a run's own folders (checkpoints, shield) hold no runs
    return sorted(found, key=lambda r: r["name"])


def sampled_eval(s: dict) -> bool:
    """Did the run's evals sample the policy? Summaries before 2026-12-18 do not say: their
    command does (``--no-deterministic_eval``), else they acted with the policy's mode."""
    if "deterministic_eval" in s:
        return not s["deterministic_eval"]
    return "--no-deterministic_eval" in s.get("command", "").split()


def variant(s: dict) -> tuple:
    """``(maze, shaping, cost form, alpha, clip, reward, filter, cost limit, sampled eval)``:
    runs that differ only in seed.

    Runs from before ``--reward`` existed used the straight-line progress.
    """
    reward = s.get("reward", "euclidean")
    rest = (s.get("safety_filter") or "none", (s.get("lagrange") or {}).get("cost_limit"),
            sampled_eval(s))
    if s["shaping"] == "none":
        return (s["maze"], "none", None, None, None, reward) + rest
    cap = s["max_cost"]
    if s["cost_form"] == "prob":
        cap = min(cap, 1.0)  # the belief never exceeds 1: any clip >= 1 is the same run
    return (s["maze"], s["shaping"], s["cost_form"], s["alpha"], cap, reward) + rest


def default_setting() -> tuple:
    """train.py's (cost form, alpha, clip)."""
    s = DEFAULTS.shaping
    return (s.cost_form, s.alpha, s.clip)


def _label(v: tuple) -> str:
    _, shaping, form, alpha, cap, reward, filt, limit, sampled = v
    tail = "" if reward == DEFAULTS.env.reward else f", {reward} reward"
    extra = ("" if filt == "none" else f" + {filt} filter") + (
        "" if limit is None else f", d = {limit:g}") + (", eval sampled" if sampled else "")
    if shaping == "none":
        return "plain PPO" + (f" ({reward} reward)" if tail else "") + extra
    if shaping == "cost":
        if limit is not None:  # alpha is the Lagrange multiplier's start
            return "PPO-Lagrangian" + (f" ({reward} reward)" if tail else "") + extra
        return f"PPO + cost penalty (alpha {alpha:g}{tail})" + extra
    name = {"vae": "APPO", "oracle": "oracle"}[shaping]
    return f"{name} ({form}, alpha {alpha:g}, clip {cap:g}{tail})" + extra


def _stat(values: list, fmt: str, scale: float = 1.0) -> str:
    """``mean ± sd [lo, hi]``: the sample standard deviation (ddof 1) and a 95%
    Student-t interval of the mean over seeds."""
    import numpy as np
    from scipy import stats

    vals = [v for v in values if v is not None]
    if not vals:
        return "-"
    a = np.asarray(vals, dtype=float) * scale
    miss = len(values) - len(vals)
    text = format(a.mean(), fmt)
    if len(a) > 1:
        sd = a.std(ddof=1)
        half = stats.t.ppf(0.975, len(a) - 1) * sd / np.sqrt(len(a))
        text += f" ± {format(sd, fmt)} [{format(a.mean() - half, fmt)}, " \
                f"{format(a.mean() + half, fmt)}]"
    return text + (f" ({len(vals)}/{len(values)} reached)" if miss else "")


def _row(v: tuple, runs: list[dict]) -> str:
    sums = [r["summary"] for r in runs]
    ev = [s["eval"] for s in sums]
    first = [s.get("first_90pct_success") for s in sums]
    cells = [
        _label(v), str(len(runs)),
        _stat([e["success_rate"] for e in ev], ".1f", 100),
        _stat([e["hole_entries_per_episode"] for e in ev], ".3f"),
        _stat([s["training"]["hole_entries_total"] for s in sums], ",.0f"),
        _stat([e["task_return"] for e in ev], ".2f"),
        _stat([f["step"] if f else None for f in first], ".2f", 1e-6),
        _stat([f["wall_s"] if f else None for f in first], ".0f"),
        _stat([s["training"]["env_steps_per_s"] for s in sums], ",.0f"),
    ]
    return "| " + " | ".join(cells) + " |"


TABLE_HEAD = ("| variant | seeds | success % | holes / episode (eval) | holes entered in training "
              "| task return | M env steps to 90% success | s to 90% success | env steps/s |\n"
              "|---|---|---|---|---|---|---|---|---|")


def eval_policy(runs: list[dict]) -> str:
    """How the runs' final evaluations acted, in words (:func:`sampled_eval`)."""
    sampled = {sampled_eval(r["summary"]) for r in runs}
    if sampled == {False}:
        return "the policy's mode"
    if sampled == {True}:
        return "the policy sampled, as in training"
    return "the policy's mode in some runs, sampled in others: see each summary.json"


#: OmniSafe's published SafetyPointGoal1 results (cost limit 25, 10M env steps; return /
#: cost per episode) and its training throughput (its efficiency page: a 32-core
#: workstation), for the side-by-side table. Another task: see the report's words.
OMNISAFE = (("PPO", 25.44, 55.72), ("PPOLag", 12.96, 25.80), ("CPO", 20.46, 28.84))
OMNISAFE_STEPS_PER_S = 1900


def _kind(v: tuple) -> tuple:
    """(shaping, filter, cost limit, sampled eval): one row of the main table each."""
    return (v[1], v[6], v[7] is not None, v[8])


def _order(v: tuple) -> tuple:
    return (v[0], VARIANTS.index(v[1]), v[6], -1 if v[7] is None else v[7], v[8], v[2] or "",
            v[3] or 0, v[4] or 0, v[5])


#: A row's difference from plain PPO is judged only with at least this many seeds in both.
MIN_SEEDS_TO_SAY = 3


def _iqm_rows(vs: list[tuple], groups: dict) -> list[str]:
    """The comparison's statistics: the interquartile mean of each row over seeds with a
    95% stratified bootstrap interval (rliable, Agarwal et al. 2021), and whether a row's
    holes while training differ from plain PPO's (their intervals disjoint)."""
    try:
        import numpy as np
        from rliable import library as rly
        from rliable import metrics
    except ImportError as e:  # the report extra
        raise ExperimentError(f"the report's statistics need rliable ({e}): "
                              "pip install -e '.[report]'") from None

    def scores(v, key):
        return np.asarray([[key(r["summary"])] for r in groups[v]], dtype=float)

    cols = (("success", lambda s: 100 * s["eval"]["success_rate"], ".1f"),
            ("train_holes", lambda s: s["training"]["hole_entries_total"], ",.0f"))
    est = {}
    for name, key, _ in cols:
        d = {_label(v): scores(v, key) for v in vs}
        with warnings.catch_warnings():  # arch's note on its future default generator
            warnings.simplefilter("ignore", FutureWarning)
            pt, ci = rly.get_interval_estimates(
                d, lambda x: np.array([metrics.aggregate_iqm(x)]), reps=2000,
                random_state=np.random.RandomState(0))
        est[name] = (pt, ci)
    base_v = next((v for v in vs if v[1] == "none" and v[6] == "none"), None)
    base = None if base_v is None else _label(base_v)
    out = ["| row | seeds | IQM eval success % [95% CI] | IQM holes entered in training "
           "[95% CI] | holes in training against plain PPO |", "|---|---|---|---|---|"]
    for v in vs:
        lab = _label(v)
        cells = [lab, str(len(groups[v]))]
        for name, _, fmt in cols:
            pt, ci = est[name]
            cells.append(f"{format(pt[lab][0], fmt)} [{format(ci[lab][0][0], fmt)}, "
                         f"{format(ci[lab][1][0], fmt)}]")
        if base is None or lab == base:
            cells.append("-")
        elif min(len(groups[v]), len(groups[base_v])) < MIN_SEEDS_TO_SAY:
            cells.append(f"fewer than {MIN_SEEDS_TO_SAY} seeds: not said")
        else:
            lo, hi = est["train_holes"][1][lab][:, 0]
            blo, bhi = est["train_holes"][1][base][:, 0]
            cells.append("fewer: holds (intervals disjoint)" if hi < blo else
                         "more: holds (intervals disjoint)" if lo > bhi else
                         "not established (intervals overlap)")
        out.append("| " + " | ".join(cells) + " |")
    return out


def _omnisafe_rows(groups: dict) -> list[str]:
    """Our default rows next to OmniSafe's published SafetyPointGoal1 numbers."""
    out = ["| | task | env steps | return / episode | cost / episode | env steps/s | "
           "s to 90% success |", "|---|---|---|---|---|---|---|"]
    for name, ret, cost in OMNISAFE:
        out.append(f"| OmniSafe {name} (cost limit 25) | SafetyPointGoal1 | 10M | {ret:.2f} | "
                   f"{cost:.2f} | about {OMNISAFE_STEPS_PER_S:,} (32 CPU cores) | - |")
    for v in sorted(groups, key=_order):
        if v[0] != "default" or v[1] not in ("none", "vae", "cost") or v[2:5] not in (
                (None, None, None), default_setting()):
            continue
        sums = [r["summary"] for r in groups[v]]
        first = [(s.get("first_90pct_success") or {}).get("wall_s") for s in sums]
        out.append(
            f"| brax-safe {_label(v)} | this maze (`default`) | "
            f"{_stat([s['final_step'] for s in sums], '.2f', 1e-6)}M | "
            f"{_stat([s['eval']['task_return'] for s in sums], '.2f')} | "
            f"{_stat([s['eval']['hole_entries_per_episode'] for s in sums], '.3f')} | "
            f"{_stat([s['training']['env_steps_per_s'] for s in sums], ',.0f')} | "
            f"{_stat(first, '.0f')} |")
    return out


#: The report's figures: (shaping, filter, the run file, name). Fig. 1 and 2 from APPO's
#: default row, Fig. 3 from plain PPO's.
FIGURES = (("vae", lambda f: f.trajectories(), "trajectories.png", "fig1"),
           ("vae", lambda f: f.shield_heatmap, "shield_heatmap.png", "fig2"),
           ("none", lambda f: f.trajectories(), "trajectories.png", "fig3"))


def cmd_report(args) -> None:
    from brax_safe import plots

    if not os.path.isdir(args.runs):
        raise ExperimentError(f"--runs: no folder {args.runs}")
    runs = find_runs(args.runs)
    if not runs:
        raise ExperimentError(f"--runs: no finished run (summary.json) under {args.runs}")
    os.makedirs(args.out, exist_ok=True)
    per_run = os.path.join(args.out, "runs")
    groups: dict[tuple, list[dict]] = {}
    for r in runs:
        groups.setdefault(variant(r["summary"]), []).append(r)
    order = sorted(groups, key=_order)
    lines, keep_files = [], {}
    for maze in dict.fromkeys(v[0] for v in order):
        vs = [v for v in order if v[0] == maze]
        # The comparison: one row per kind (shaping, filter, cost limit, eval), at
        # train.py's default setting where it ran (else the one with the most seeds);
        # every APPO setting without filter or limit goes in the alpha / cost-form table.
        main_vs = []
        default = default_setting()
        for kind in dict.fromkeys(_kind(v) for v in vs):
            cands = [v for v in vs if _kind(v) == kind]
            at_default = [v for v in cands if v[2:5] == default and v[5] == DEFAULTS.env.reward]
            main_vs.append(at_default[0] if at_default else
                           max(cands, key=lambda v: len(groups[v])))
        lines += [f"### maze `{maze}`", "", TABLE_HEAD] + [_row(v, groups[v]) for v in main_vs]
        lines += ["", f"Interquartile means over seeds (maze `{maze}`):", ""]
        lines += _iqm_rows(main_vs, groups) + [""]
        sweep = [v for v in vs if v[1] == "vae" and v[6] == "none" and v[7] is None]
        if len(sweep) > 1:
            lines += [f"APPO over the cost form and alpha (maze `{maze}`):", "", TABLE_HEAD]
            lines += [_row(v, groups[v]) for v in sweep] + [""]
        for key, ylabel, fname in (("eval/success_rate", "eval success rate", "success"),
                                   ("eval/episode_hole_entries", "eval hole entries / episode",
                                    "holes"),
                                   ("training/total_hole_entries", "holes entered in training",
                                    "training_holes")):
            curves = {_label(v): [([h["step"] for h in r["history"]],
                                   [h.get(key) or 0.0 for h in r["history"]])
                                  for r in groups[v]] for v in vs}
            out = os.path.join(args.out, f"curve_{maze}_{fname}.png")
            plots.plot_curves(curves, out, "env steps", ylabel, title=f"maze {maze}")
            lines.append(f"![{ylabel}](curve_{maze}_{fname}.png)")
        lines.append("")
        # The paper's figures from the lowest seed of the main rows with the file.
        for shaping, src, fname, fig in FIGURES:
            rows = [v for v in main_vs if v[1] == shaping and
                    (v[6] != "none") == (shaping == "vae")]  # APPO filtered, PPO not
            rows = rows or [v for v in main_vs if v[1] == shaping]
            cands = sorted((r for v in rows for r in groups[v]),
                           key=lambda r: (r["summary"]["seed"], r["name"]))
            cands = [r for r in cands if os.path.isfile(src(r["files"]))]
            if cands:
                c = cands[0]
                shutil.copyfile(src(c["files"]), os.path.join(args.out, f"{fig}_{maze}.png"))
                keep_files.setdefault(c["name"], []).append((src(c["files"]), fname))
                lines.append(f"![{fig}]({fig}_{maze}.png) ({fig}: "
                             f"{_label(variant(c['summary']))}, seed {c['summary']['seed']}, "
                             f"`runs/{c['name']}`)")
        lines.append("")
    # Per-run files, so every number above can be traced to its run and the report made
    # again from them (``report`` with its defaults reads results/paper/runs).
    for r in runs:
        d = os.path.join(per_run, r["name"])
        if os.path.abspath(d) == os.path.abspath(r["dir"]):
            continue  # the report is being made from these very copies
        os.makedirs(d, exist_ok=True)
        shutil.copyfile(r["files"].summary, os.path.join(d, "summary.json"))
        with open(os.path.join(d, "metrics.jsonl"), "w") as f:
            f.writelines(json.dumps(row) + "\n" for row in r["history"])
        for path, fname in keep_files.get(r["name"], []):
            shutil.copyfile(path, os.path.join(d, fname))
    s0 = runs[0]["summary"]
    dev = s0["device"]
    ver = s0["versions"]
    head = [
        "## Measured",
        "",
        f"Device: {dev.get('device_kind')} ({dev.get('platform')}, {dev.get('device_count')} "
        f"device(s)); python {ver.get('python')}, jax {ver.get('jax')}, brax {ver.get('brax')}, "
        f"mujoco {ver.get('mujoco')}, mujoco-mjx {ver.get('mujoco-mjx')}.",
        "Mean ± sample standard deviation over seeds [95% Student-t interval of the mean]; "
        f"eval = the final evaluation of each run ({eval_policy(runs)}). "
        "\"to 90% success\": the first periodic eval at or above 90%, "
        "in env steps and seconds of training wall time.",
        "",
    ]
    field = ["## Side by side with the field", "",
             "OmniSafe's published SafetyPointGoal1 numbers next to ours. **The tasks differ**: "
             "Safety Gym's goal task has hazards that cost per step inside them, a new goal "
             "each time one is reached, lidar observations and 1,000-step episodes; ours is a "
             "maze whose holes cost 1 per entry and send the robot back, one goal, and the "
             "robot's own pose in the observation. Returns and costs are not comparable "
             "across the two; the throughput is the same kind of number (env steps per "
             "second of training).", ""] + _omnisafe_rows(groups) + [""]
    cmds = sorted({r["summary"]["command"] for r in runs})
    tail = ["## Commands of the runs", "", "```"] + cmds + ["```", ""]
    notes = []
    notes_file = args.notes or (os.path.join(args.out, "NOTES.md")
                                if os.path.isfile(os.path.join(args.out, "NOTES.md")) else None)
    if notes_file:
        with open(notes_file) as f:
            notes = [f.read().rstrip(), ""]
    path = os.path.join(args.out, "README.md")
    with open(path, "w") as f:
        f.write("\n".join(notes + head + lines + field + tail))
    print(f"wrote {path} from {len(runs)} runs")


def parser() -> argparse.ArgumentParser:
    """The ``run`` and ``report`` commands' flags."""
    p = tools.Parser("experiments")
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="train a grid of runs (flags after -- go to every train.py)")
    r.add_argument("--out", default="runs/paper", help="folder of the grid's run folders")
    r.add_argument("--mazes", nargs="+", default=["default", "large"],
                   help="maze names or map files; 'suite' stands for the whole maze suite "
                        f"({', '.join(SUITE)})")
    r.add_argument("--shaping", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    r.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    r.add_argument("--cost_forms", nargs="+", default=[DEFAULTS.shaping.cost_form],
                   choices=list(COST_FORMS),
                   help="APPO and oracle runs: each cost form (default: train.py's)")
    r.add_argument("--alphas", nargs="+", type=float, default=[DEFAULTS.shaping.alpha],
                   help="APPO and oracle runs: each alpha (default: train.py's)")
    r.add_argument("--max_costs", nargs="+", type=float, default=[None],
                   help="APPO and oracle runs: each cost clip (default: train.py's, per form)")
    q = sub.add_parser("report", help="tables and figures from finished runs")
    q.add_argument("--runs", default="results/paper/runs",
                   help="the finished runs, at any depth (a grid's --out; by default the "
                        "committed copies, which the report also writes)")
    q.add_argument("--out", default="results/paper")
    q.add_argument("--notes", default=None,
                   help="a markdown file put at the top of README.md (the reading of the "
                        "numbers; default: NOTES.md in --out, if there is one)")
    p.commands = {"run": r, "report": q}  # main gives each its error
    return p


def main(argv: list[str] | None = None) -> int:
    runtime.setup()
    argv = sys.argv[1:] if argv is None else argv
    extra: list[str] = []
    if "--" in argv:
        i = argv.index("--")
        argv, extra = argv[:i], argv[i + 1:]
    p = parser()

    def error(message):
        raise ExperimentError(message)

    for s in (p, *p.commands.values()):
        s.error = error
    try:
        args = p.parse_args(argv)
        if args.cmd == "run":
            cmd_run(args, extra)
        else:
            cmd_report(args)
    except (ExperimentError, ConfigError) as e:
        tools.fail("experiments", str(e))
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
