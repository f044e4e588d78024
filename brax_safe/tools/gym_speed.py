"""Steps per second of the gym envs: ``python -m brax_safe.tools.gym_speed``.

One ``brax_safe.gym.make`` env, the plain Gymnasium env of it
(``SafetyGymnasium2Gymnasium``), ``gymnasium.make``'s registered env (order enforcing
included), and a batch of ``--batch`` envs, each timed over ``--steps`` steps of a zero
action, in turns (``--repeats`` rounds: a busy machine slows every row alike); the
median of the rounds. Prints a table and writes ``--json`` (rows, machine, versions).
"""

from __future__ import annotations

import functools
import sys
import time

from brax_safe import tools


def _time(env, steps: int, seed: int, *, safe_api: bool, batch: bool) -> float:
    import numpy as np

    action = np.zeros(env.action_space.shape, np.float32)
    env.reset(seed=seed)
    t0, n = time.perf_counter(), 0
    while n < steps:
        out = env.step(action)
        n += 1
        if not batch:  # a batch resets its own ended envs
            terminated, truncated = (out[3], out[4]) if safe_api else (out[2], out[3])
            if terminated or truncated:
                env.reset()
    return steps * (env.num_envs if batch else 1) / (time.perf_counter() - t0)


def measure(maze: str, steps: int, repeats: int, batch: int) -> list[dict]:
    """The rows: ``{"row", "envs", "steps_per_s", "rounds"}``."""
    import gymnasium
    import numpy as np

    from brax_safe import gym as bg

    envs = {
        "brax_safe.gym.make": (bg.make(maze=maze), True, False),
        "SafetyGymnasium2Gymnasium": (bg.SafetyGymnasium2Gymnasium(bg.make(maze=maze)),
                                      False, False),
        "gymnasium.make": (gymnasium.make(bg.gymnasium_id(maze)), False, False),
        f"brax_safe.gym.make(num_envs={batch})": (bg.make(maze=maze, num_envs=batch), True,
                                                  True),
    }
    for env, safe_api, is_batch in envs.values():  # compile first
        _time(env, 10, 0, safe_api=safe_api, batch=is_batch)
    rounds = tools.in_turns({k: functools.partial(_time, env, steps, safe_api=api, batch=b)
                             for k, (env, api, b) in envs.items()}, repeats)
    return [{"row": k, "envs": batch if envs[k][2] else 1, "steps_per_s": float(np.median(v)),
             "rounds": v} for k, v in rounds.items()]


def main(argv: list[str] | None = None) -> int:
    p = tools.Parser("gym_speed", description=__doc__.splitlines()[0])
    p.add_argument("--maze", default="corridor")
    p.add_argument("--steps", type=int, default=1000, help="steps per row and round")
    p.add_argument("--repeats", type=int, default=5, help="rounds, rows in turn")
    p.add_argument("--batch", type=int, default=256, help="the batch row's num_envs")
    p.add_argument("--json", default=None, help="write the rows here")
    args = p.parse_args(argv)
    if min(args.steps, args.repeats, args.batch) < 1:
        return tools.fail("gym_speed", "--steps, --repeats and --batch must be >= 1")
    from brax_safe import runtime

    runtime.quiet_mjx_import()
    rows = measure(args.maze, args.steps, args.repeats, args.batch)
    single = rows[0]["steps_per_s"]
    print(f"| env ({args.maze}) | envs | env steps/s (median of {args.repeats}) | "
          "x brax_safe.gym.make |")
    print("|---|---|---|---|")
    for r in rows:
        print(f"| `{r['row']}` | {r['envs']} | {r['steps_per_s']:,.0f} | "
              f"{r['steps_per_s'] / single:.2f} |")
    if args.json:
        tools.write_rows(args.json, "gym_speed", argv, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
