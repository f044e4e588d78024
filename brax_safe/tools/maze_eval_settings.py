"""The table "one checkpoint, four ways to evaluate it" of results/mazes/README.md.

    python -m brax_safe.tools.maze_eval_settings      # prints it (markdown)

Reads ``eval_settings/<maze>_s<seed>/``: each run's summary.json and metrics.jsonl (its
training, at the defaults of 2026-12-17: the policy's mode in eval, the braking backup)
and the ``eval-<step>[.<n>].json`` that ``python train.py --eval_only --run_dir <run>
--eval_episodes 64 [--deterministic_eval | --no-deterministic_eval] [--filter_fallback
F]`` wrote, each naming its settings. The latest file of each setting is used (the
earlier nearest evaluations tried half the thrust too; the results were the same).
"""

from __future__ import annotations

import glob
import json
import os

#: The page, from the project root (run it from there).
HERE = os.path.join("results", "mazes")


def main() -> None:
    print("| run | eval policy | refused proposal | episodes | eval success % | "
          "eval holes / episode | filter interventions per step |")
    print("|---|---|---|---|---|---|---|")
    for run in sorted(glob.glob(os.path.join(HERE, "eval_settings", "*"))):
        latest = {}
        files = glob.glob(os.path.join(run, "eval-*.json"))
        order = sorted(files, key=lambda f: int(os.path.basename(f).split(".")[1])
                       if os.path.basename(f).count(".") == 2 else 1)
        for f in order:
            ev = json.load(open(f))
            st = ev["settings"]
            latest[(st["deterministic_eval"], st["filter_fallback"])] = ev
        for (det, fb), ev in sorted(latest.items(), key=lambda kv: (not kv[0][0], kv[0][1])):
            print(f"| `{os.path.basename(run)}` | {'mode' if det else 'sampled'} | "
                  f"{'brake (backup)' if fb == 'backup' else 'coast, then brake (nearest)'} | "
                  f"{ev['num_episodes']} | {100 * ev['success_rate']:.1f} | "
                  f"{ev['hole_entries_per_episode']:.2f} | {ev['filter_rate']:.3f} |")


if __name__ == "__main__":
    main()
