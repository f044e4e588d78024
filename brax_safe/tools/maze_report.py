"""The maze table of results/mazes/README.md from the committed runs (summary.json +
metrics.jsonl).

    python -m brax_safe.tools.maze_report            # prints the table (markdown)

A run folder ``runs/<device>_<maze>[-<steps>]_s<seed>/`` belongs to the row
``<device>_<maze>[-<steps>]``. For each row: the mean, the sample standard deviation
and a 95% t interval over seeds (scipy) of the final eval's success and holes per
episode (the policy sampled or its mode, as the eval column says), the holes entered
while training, the env steps to the
first periodic eval at or above 90% success (a seed that never got there counts as not
reached, and the column says how many did) and the training episodes' success in the
last iteration (the stochastic policy); the machine and the versions from the runs'
summary.json.
"""

from __future__ import annotations

import os

from brax_safe.tools import experiments, safety_report

#: The page, from the project root (run it from there).
HERE = os.path.join("results", "mazes")
stats = safety_report.stats
sampled_eval = experiments.sampled_eval  # the report's own reading of a run's eval policy

#: The bar of issue 22's done-when: eval success and holes per eval episode.
BAR_SUCCESS, BAR_HOLES = 0.9, 0.1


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


if __name__ == "__main__":
    main()
