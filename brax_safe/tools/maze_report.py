"""The maze table of results/mazes/README.md from the committed runs (summary.json +
metrics.jsonl).

    python -m brax_safe.tools.maze_report            # prints the tables (markdown)

A run folder ``runs/<device>_<maze>[-<steps>]_s<seed>/`` belongs to the row
``<device>_<maze>[-<steps>]``. For each row: the mean, the sample standard deviation
and a 95% t interval over seeds (scipy) of the final eval's success and holes per
episode (the policy sampled or its mode, as the eval column says), the holes entered
while training, the env steps to the
first periodic eval at or above 90% success (a seed that never got there counts as not
reached, and the column says how many did) and the training episodes' success in the
last iteration (the stochastic policy); the machine and the versions from the runs'
summary.json.

Then the table of issue 37 at today's defaults (:data:`TODAY`: each maze's runs): each
maze's budget, the route check after training, the final eval's success and holes, the
holes to learn, the first 90% eval and each run's wall time against the 15 minutes the
issue allows: as measured, side by side with other runs, and alone for the mazes in
:data:`LONE` (a run whose wall time side by side was the longest, made again with nothing
else on the machine; its evals are its twin's, step for step: tests/test_results_scripts)
and :data:`ALONE` (every run made alone).
The bar reads the lone time where there is one, and each run's success over
:data:`LONG_EVAL` episodes of its final checkpoint (``--eval_only``) where it has one.

Last, per seed, the curriculum mazes at ``--intervention_penalty`` 0 (the default) and
0.02, tried as their default on 2026-12-23's night and not kept (:data:`PENALTY_ROWS`).
"""

from __future__ import annotations

import glob
import json
import os
import re

from brax_safe.runs import RunDir, kept_step
from brax_safe.tools import experiments, safety_report

#: The page, from the project root (run it from there).
HERE = os.path.join("results", "mazes")
stats = safety_report.stats
sampled_eval = experiments.sampled_eval  # the report's own reading of a run's eval policy

#: The bar of issue 22's done-when: eval success and holes per eval episode.
BAR_SUCCESS, BAR_HOLES = 0.9, 0.1
#: Issue 37's: at most this long a run on the 2-core machine, s.
BAR_WALL_S = 15 * 60

#: Today's defaults (the online shield from an empty D, the maze's route budget; the start
#: curriculum and the reward round U on the routes longer than 12 m): each maze's run
#: folders, from the project root (``results/<page>/runs/<row>_s<seed>``).
TODAY = {
    "default": ["safe_default/runs/cpu_default_default-support_s{0,1,2}"],
    # Seed 1's run of before handed over another checkpoint than its final one and its
    # checkpoints are gone: made again at --policy_checkpoint best (2026-12-24).
    "corridor": ["safe_default/runs/cpu_default_corridor-support_s{0,2}",
                 "mazes/runs/cpu-kept_corridor_s1"],
    **{m: [f"mazes/runs/cpu-today_{m}_s{{0,1,2}}"] for m in
       ("deadends", "rooms", "shortcut")},
    # The curriculum mazes at 2.5 times the default budget since 2026-12-23's evening
    # (curriculum.MIN_BUDGET; each run alone). Before: cpu-budget2x_field (twice), and
    # cpu-cover_narrow, cpu-cover_zigzag (twice, their walls as overlapping boxes) and
    # cpu-curriculum-around_large (twice by its route).
    **{m: [f"mazes/runs/cpu-budget2.5x_{m}_s{{0,1,2}}"] for m in
       ("field", "narrow", "zigzag", "large")},
    "big": ["mazes/runs/cpu-curriculum-around_big_s{0,1,2}"],  # its runs: the GPU jobs
}


#: The lone reruns (jobs file ``results/mazes/cpu_jobs/lone.txt``): by maze, the seed of
#: :data:`TODAY`'s run made again alone, into ``results/mazes/lone/<maze>_s<seed>``.
LONE = {"default": 0, "corridor": 0, "deadends": 0, "rooms": 2}
#: The mazes whose :data:`TODAY` runs each ran alone, one after another (jobs files
#: ``results/mazes/cpu_jobs/budget2.5x.txt`` and ``late_seeds_budget2.5x.txt``): their
#: wall times as measured are alone.
ALONE = {"field", "narrow", "zigzag", "large"}


def lone_pair(maze: str) -> tuple[str, str]:
    """``(the lone rerun's folder, the TODAY run it repeats)``, from the project root."""
    seed = LONE[maze]
    twin, = [f for p in TODAY[maze] for f in _folders(p) if f.endswith(f"_s{seed}")]
    return os.path.join("results", "mazes", "lone", f"{maze}_s{seed}"), twin


def load():
    """``{row: [run, ...]}`` of ``results/mazes/runs/`` (safety_report.load's layout)."""
    return safety_report.load(page=HERE)


def row(name, runs) -> str:
    done = [r for r in runs if r["summary"]]
    ev = [r["summary"]["eval"] for r in done]
    first = [(r["summary"].get("first_90pct_success") or {}).get("step") for r in done]
    reached = [f / 1e6 for f in first if f is not None]
    ok = all(e["success_rate"] >= BAR_SUCCESS and e["hole_entries_per_episode"] <= BAR_HOLES
             for e in ev)
    last = [next((x["training/success_rate"] for x in reversed(r["rows"])
                  if x.get("training/success_rate") is not None), None) for r in done]
    s0 = done[0]["summary"] if done else {}
    modes = {sampled_eval(r["summary"]) is False for r in done}
    policy = {frozenset({True}): "mode", frozenset({False}): "sampled"}.get(frozenset(modes),
                                                                          "mixed")
    return (f"| `{name}` | {len(done)} | {policy} | "
            f"{stats([100 * e['success_rate'] for e in ev])} | "
            f"{stats([e['hole_entries_per_episode'] for e in ev])} | "
            f"{stats([r['summary']['training']['hole_entries_total'] for r in done])} | "
            f"{stats(reached)} ({len(reached)} of {len(done)}) | "
            f"{stats([100 * x for x in last if x is not None])} | "
            f"{s0.get('final_step', 0) / 1e6:.2f}M | {'yes' if ok and done else 'no'} |")


def machine(groups) -> str:
    for runs in groups.values():
        for r in runs:
            if r["summary"]:
                s = r["summary"]
                v = s["versions"]
                d = s["device"]
                return (f"{d['device_kind']} ({d['platform']}, {d['device_count']} device); "
                        + ", ".join(f"{k} {v[k]}" for k in sorted(v)))
    return "-"


def _folders(pattern: str) -> list[str]:
    head, _, rest = pattern.partition("{")
    if not rest:
        return [os.path.join("results", pattern)]
    options, _, tail = rest.partition("}")
    return [os.path.join("results", head + o + tail) for o in options.split(",")]


#: The episodes of a final checkpoint's ``--eval_only`` that the table reads beside the run's
#: own final eval (32 episodes in CPU mode: a 95% interval of about +-10 points at 90%).
LONG_EVAL = 256


def kept_checkpoint(folder: str, summary: dict) -> int:
    """The checkpoint the run hands over at today's ``--policy_checkpoint best``: its
    summary's where it says (runs since 2026-12-24), else ``runs.kept_step`` over its
    committed history (every eval after step 0 wrote a checkpoint)."""
    if summary.get("policy"):
        return summary["policy"]["checkpoint_step"]
    rows = RunDir(folder).history()
    limit = (summary.get("lagrange") or {}).get("cost_limit")
    pick = kept_step(rows, [r["step"] for r in rows if r["step"] > 0], limit)
    return summary["final_step"] if pick is None else pick[0]


def long_eval(folder: str, summary: dict, step: int | None = None) -> dict | None:
    """The run's ``eval-<step>[.<n>].json`` (default: its final step's) of
    :data:`LONG_EVAL` episodes with the run's own eval settings (``python train.py
    --eval_only --run_dir <run> --eval_episodes 256``), or None."""
    step = summary["final_step"] if step is None else step
    for name in sorted(os.listdir(folder)):
        if name.split(".")[0] == f"eval-{step}" and name.endswith(".json"):
            e = json.load(open(os.path.join(folder, name)))
            same = all(e["settings"][k] == summary[k] for k in
                       ("seed", "filter_fallback", "deterministic_eval"))
            if same and e["num_episodes"] == LONG_EVAL:
                return e
    return None


#: What the bar reads of a run whose kept checkpoint is not its final one and has no
#: :data:`LONG_EVAL`-episode eval: nothing, so it fails.
NOT_EVALUATED = {"success_rate": float("nan"), "hole_entries_per_episode": float("nan")}


def today_row(maze: str, patterns: list[str]) -> str:
    """One maze's row of the table at today's defaults (missing runs count as not run).
    The success bar reads each run's :data:`LONG_EVAL`-episode eval of the checkpoint it
    hands over (:func:`kept_checkpoint`) where it has one, else its final eval (of that
    checkpoint where it is the final one; else the run fails the bar)."""
    folders = [f for p in patterns for f in _folders(p)]
    have = [f for f in folders if os.path.exists(os.path.join(f, "summary.json"))]
    done = [json.load(open(os.path.join(f, "summary.json"))) for f in have]
    kept = [kept_checkpoint(f, s) for f, s in zip(have, done, strict=True)]
    longer = [long_eval(f, s, k) for f, s, k in zip(have, done, kept, strict=True)]
    ev = [s["eval"] for s in done]
    # The run's own final eval is of the kept checkpoint where its summary names it, else
    # (a run of before 2026-12-24) of its final one.
    bar = [lg or (e if k == s.get("policy", {}).get("checkpoint_step", s["final_step"])
                  else NOT_EVALUATED)
           for lg, e, k, s in zip(longer, ev, kept, done, strict=True)]
    long_col = (stats([100 * lg["success_rate"] for lg in longer])
                if done and all(longer) else "-")
    routes = {("open" if s["route"]["open"] else "CLOSED") + (
        f", {s['route']['length_m']:.1f} m" if s["route"]["open"] else "") for s in done
        if s.get("route")}
    first = [(s.get("first_90pct_success") or {}).get("step") for s in done]
    reached = [f / 1e6 for f in first if f is not None]
    wall = [s["timeline"]["final_eval_done_s"] for s in done]
    lone = lone_pair(maze)[0] if maze in LONE else None
    alone = "-"
    if lone and os.path.exists(os.path.join(lone, "summary.json")):
        t = json.load(open(os.path.join(lone, "summary.json")))["timeline"]
        alone = f"{t['final_eval_done_s']:,.0f} (seed {LONE[maze]})"
        wall_bar = t["final_eval_done_s"]
    elif maze in ALONE and wall:
        alone, wall_bar = "each seed's, as measured", max(wall)
    else:
        wall_bar = max(wall) if wall else None
    ok = len(done) >= 3 and all(
        e["success_rate"] >= BAR_SUCCESS and e["hole_entries_per_episode"] <= BAR_HOLES
        for e in bar)
    return (f"| `{maze}` | {len(done)} of {len(folders)} | "
            f"{done[0]['final_step'] / 1e6:.2f}M | {'; '.join(sorted(routes)) or '-'} | "
            f"{stats([100 * e['success_rate'] for e in ev])} | {long_col} | "
            f"{stats([e['hole_entries_per_episode'] for e in ev])} | "
            f"{stats([s['accounting']['holes_to_learn'] for s in done])} | "
            f"{stats(reached)} ({len(reached)} of {len(done)}) | "
            f"{', '.join(f'{w:,.0f}' for w in wall)} | {alone} | "
            f"{'yes' if ok else 'no'} | "
            f"{'yes' if wall_bar is not None and wall_bar <= BAR_WALL_S else 'no'} |"
            if done else f"| `{maze}` | 0 of {len(folders)} | not run |||||||||||")


#: The per-seed table of the intervention penalty tried as a default (2026-12-23's night):
#: the curriculum mazes' runs at 0 and at 0.02, ``results/mazes/runs/<row>_<maze>_s<seed>``.
PENALTY_ROWS = ("cpu-budget2.5x", "cpu-penalty")
PENALTY_MAZES = ("narrow", "field", "zigzag", "large")


def at_r_step(folder: str, maze_name: str) -> int | None:
    """The first eval step whose curriculum reach is R's (the whole route), or None."""
    from brax_safe import curriculum
    from envs.maze import load_maze

    moves = curriculum.StartCurriculum.for_maze(load_maze(maze_name), window=64).start_moves
    rows = [json.loads(line) for line in open(os.path.join(folder, "metrics.jsonl"))]
    return next((r["step"] for r in rows if (r.get("training/curriculum_reach") or 0) >= moves),
                None)


def penalty_rows() -> list[str]:
    """Per maze and seed: the 256-episode eval success and the share of its steps the filter
    replaced at --intervention_penalty 0 and 0.02, and at 0.02 the holes to learn, the first
    90% eval, the step the curriculum reached R and the wall time (each run alone)."""
    def run(row, maze, seed):
        f = os.path.join(HERE, "runs", f"{row}_{maze}_s{seed}")
        if not os.path.exists(os.path.join(f, "summary.json")):
            return f, None, None
        s = json.load(open(os.path.join(f, "summary.json")))
        return f, s, long_eval(f, s)

    out = []
    for maze in PENALTY_MAZES:
        for seed in range(3):
            (_, _, lg0), (f1, s1, lg1) = (run(r, maze, seed) for r in PENALTY_ROWS)
            if not (lg0 and lg1):
                continue
            first = (s1.get("first_90pct_success") or {}).get("step")
            at_r = at_r_step(f1, maze)
            out.append(
                f"| `{maze}`, {seed} | {lg0['success_rate']:.3f} | {lg1['success_rate']:.3f} | "
                f"{100 * lg0['filter_rate']:.1f}% | {100 * lg1['filter_rate']:.1f}% | "
                f"{lg1['hole_entries_per_episode']:g} | {s1['accounting']['holes_to_learn']} | "
                f"{'-' if first is None else f'{first / 1e6:.2f}M'} | "
                f"{'-' if at_r is None else f'{at_r / 1e6:.2f}M'} | "
                f"{s1['timeline']['final_eval_done_s']:,.0f} |")
    return out


def kept_rows() -> list[str]:
    """Per run at today's defaults (:data:`TODAY`) whose kept checkpoint
    (``--policy_checkpoint best``) is not its final one: both, each with its periodic eval
    (32 episodes) and its :data:`LONG_EVAL`-episode eval (success, holes per episode)."""
    def periodic(folder, step):
        return next(r["eval/success_rate"] for r in RunDir(folder).history()
                    if r["step"] == step)

    def cell(lg):
        return "-" if lg is None else (f"{lg['success_rate']:.3f}, "
                                       f"{lg['hole_entries_per_episode']:g}")

    out = []
    for maze, patterns in TODAY.items():
        for f in (f for p in patterns for f in _folders(p)):
            if not os.path.exists(os.path.join(f, "summary.json")):
                continue
            s = json.load(open(os.path.join(f, "summary.json")))
            final, kept = s["final_step"], kept_checkpoint(f, s)
            if kept == final:
                continue
            out.append(f"| `{maze}`, {s['seed']} | `{os.path.relpath(f, 'results')}` | "
                       f"{final / 1e6:.2f}M | {periodic(f, final):.3f} | "
                       f"{cell(long_eval(f, s))} | {kept / 1e6:.2f}M | "
                       f"{periodic(f, kept):.3f} | {cell(long_eval(f, s, kept))} |")
    return out


#: Issue 58's table: the generated mazes' runs (``results/mazes/generated/gen<N>_s<seed>``,
#: jobs file ``results/mazes/cpu_jobs/generated.txt``); its bars.
GENERATED = os.path.join(HERE, "generated")
BAR_FILTER, BAR_GEN_WALL_S = 0.2, 20 * 60


def generated_rows() -> list[str]:
    """One row per generated maze with runs: route length, budget, the final eval's
    success, holes and filter rate (mean ± sd [95% t interval] over seeds), holes to learn,
    each run's wall time, and the issue's bars per maze."""
    by: dict[int, list[dict]] = {}
    for path in glob.glob(os.path.join(GENERATED, "gen*_s*", "summary.json")):
        n = int(re.search(r"gen(\d+)_s\d+", path).group(1))
        with open(path) as f:
            by.setdefault(n, []).append(json.load(f))
    lines = []
    for n in sorted(by):
        runs = sorted(by[n], key=lambda s: s["seed"])
        ev = [s["eval"] for s in runs]
        walls = [s["timeline"]["final_eval_done_s"] for s in runs]
        ok = all(e["success_rate"] >= BAR_SUCCESS and e["hole_entries_per_episode"] <= BAR_HOLES
                 and (e["filter_rate"] or 0.0) < BAR_FILTER for e in ev)
        lines.append(
            f"| `gen:{n}` | {runs[0]['route']['maze_route_m']:.1f} | "
            f"{', '.join(str(s['seed']) for s in runs)} | {runs[0]['final_step'] / 1e6:.2f}M | "
            f"{stats([100 * e['success_rate'] for e in ev])} | "
            f"{stats([e['hole_entries_per_episode'] for e in ev])} | "
            f"{stats([100 * (e['filter_rate'] or 0.0) for e in ev])} | "
            f"{stats([s['accounting']['holes_to_learn'] for s in runs])} | "
            f"{', '.join(f'{w:.0f}' for w in walls)} | {'yes' if ok else 'no'} | "
            f"{'yes' if max(walls) <= BAR_GEN_WALL_S else 'no'} |")
    return lines


def main() -> None:
    groups = load()
    print("| maze (runs) | seeds | eval policy | eval success % | eval holes / episode | "
          "holes while "
          "training | M env steps to the first 90% eval | training success % (last "
          "iteration, stochastic policy) | steps | every seed >= 90%, <= 0.1 holes |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name in sorted(groups, key=lambda n: (n.count("-"), n)):  # today's defaults first
        print(row(name, groups[name]))
    print(f"\nMachine: {machine(groups)}.")
    print("\n| maze | runs | budget (env steps) | route check after training | eval success % "
          "(the run's own final eval; before 2026-12-24 of its final checkpoint) | "
          f"eval success % of the kept checkpoint, {LONG_EVAL} episodes | "
          "eval holes / episode | holes to learn | M env steps to the first 90% eval | "
          "wall s per run, as measured | wall s alone | every seed >= 90%, <= 0.1 holes | "
          "every run <= 15 min |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for maze, patterns in TODAY.items():
        print(today_row(maze, patterns))
    print(f"\n| maze, seed | run | final checkpoint | its periodic eval | its {LONG_EVAL} "
          f"episodes (success, holes / episode) | kept checkpoint | its periodic eval | "
          f"its {LONG_EVAL} episodes |")
    print("|---|---|---|---|---|---|---|---|")
    for line in kept_rows():
        print(line)
    print(f"\n| maze, seed | eval success, penalty 0 ({LONG_EVAL} episodes) | penalty 0.02 | "
          "eval steps the filter replaced, 0 | 0.02 | eval holes / episode, 0.02 | holes to "
          "learn, 0.02 | first eval >= 90%, 0.02 | curriculum at R, 0.02 | wall s alone, 0.02 |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for line in penalty_rows():
        print(line)
    gen = generated_rows()
    if gen:
        print("\n| maze | route m | seeds | budget (env steps) | eval success % | eval holes / "
              "episode | eval filter rate % | holes to learn | wall s per run | every seed "
              ">= 90%, <= 0.1 holes, filter < 20% | every run <= 20 min |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for line in gen:
            print(line)


if __name__ == "__main__":
    main()
