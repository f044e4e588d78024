"""A video of a trained policy: ``python -m brax_safe.tools.render RUN_DIR [--episodes 8]
[--out F]``.

Eval episodes of the checkpoint the run hands over (its ``--policy_checkpoint``: by
default its best periodic eval's), the policy acting through the run's layers as its
evals did (the safety filter included; the online shield's state at that checkpoint),
drawn by ``brax_safe.render``: a GIF by default, ``--out F.mp4`` with ffmpeg (``pip
install -e ".[video]"``), the file's suffix and ffmpeg checked before the rollout.
"""

from __future__ import annotations

import os
import subprocess
import sys

from brax_safe import tools
from brax_safe.render import belief_grid, check_out, frames, write

PROG = "python -m brax_safe.tools.render"


def main(argv: list[str] | None = None) -> int:
    p = tools.Parser("render", description="A video of a trained policy's "
                                "eval episodes.",
                                allow_abbrev=False)
    p.add_argument("run_dir", help="a run folder (runs/<run>)")
    p.add_argument("--episodes", type=int, default=8, help="episodes shown (default 8)")
    p.add_argument("--out", default=None,
                   help="the file, .gif or .mp4 (default RUN_DIR/animation-<step>.gif)")
    p.add_argument("--seed", type=int, default=0, help="the episodes' starts and noise")
    p.add_argument("--no-filter", dest="filter", action="store_false",
                   help="the bare policy, without the run's safety filter")
    a = p.parse_args(argv)
    if a.episodes < 1:
        p.error("--episodes must be >= 1")
    from brax_safe import runtime

    runtime.quiet_mjx_import()
    runtime.setup()
    from brax_safe import policy, runs

    try:
        if a.out is not None:
            check_out(a.out)  # before the rollout's half a minute, not after it
        run = policy.restore_run(a.run_dir, filter=a.filter)
        out = a.out or os.path.join(run.folder.path, f"animation-{run.restored.step}.gif")
        ev = run.evaluator(a.episodes, record=min(a.episodes, 8))(
            run.restored.params, a.seed, run.shield_state)
        title = (f"{os.path.basename(run.folder.path)} ({run.env.maze.source} maze): the "
                 f"policy of step {run.restored.step:,}, {a.episodes} eval episodes, "
                 f"{ev['success_rate']:.0%} reached, "
                 f"{ev['hole_entries_per_episode']:.2f} holes / episode")
        images = frames(run.env.maze, ev["paths"], ev["hole_hits"],
                        belief_grid(run.belief_shield), title)
        write(images, out)
    except (runs.RunError, RuntimeError) as e:  # ours: a sentence, as train.py says it
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    except (OSError, subprocess.CalledProcessError) as e:
        print(f"{PROG}: error: {runs.reason(e)}", file=sys.stderr)
        return 2
    print(f"{out}: {len(images)} frames, {a.episodes} episodes "
          f"({ev['success_rate']:.0%} reached the goal, "
          f"{ev['hole_entries_per_episode']:.2f} holes per episode)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
