"""Each built-in maze's default budget and route check (results/mazes/README.md):
``python -m brax_safe.tools.maze_budgets``.

Prints, per maze: its safe route (``Maze.route_length``), the time limit and the env-step
budget it gets by default on a CPU and on a GPU (``config.budget_for_maze``: the default
maze's budget times the route over the default maze's; in brackets the steps Brax runs,
rounded up to whole evals, where they differ), and the route check with the
ground-truth safety filter at the default margin (``envs.geodesic.route_check``): open
on every maze whose holes leave a way, and the way's length around the filter's unsafe
set. A run's own check, with its shield's belief, is in its ``summary.json`` (``route``).
"""

from __future__ import annotations

from brax_safe import config as C
from brax_safe import tools


def _budget(p: C.PPOConfig) -> str:
    """``--num_timesteps``' default, and in brackets what Brax runs where it differs (the
    budget rounded up to whole evals: ``PPOConfig.total_steps``)."""
    ran = p.total_steps()
    return f"{p.num_timesteps:,}" if ran == p.num_timesteps else f"{p.num_timesteps:,} ({ran:,})"


def rows(mazes) -> list[str]:
    import envs
    from brax_safe import safety_filter as sf
    from envs import geodesic

    cpu, gpu = C.resolve(C.DEFAULTS, "cpu"), C.resolve(C.DEFAULTS, "gpu")
    f = C.DEFAULTS.filter
    out = []
    for name in mazes:
        env = envs.PointMazeHoles(name)
        layer = sf.build(env, "oracle", f.filter_threshold, f.filter_margin, f.filter_points,
                         0.0, f.filter_fallback)
        check = geodesic.route_check(env.maze, layer.field.grid.values < layer.clearance)
        steps = [_budget(C.budget_for_maze(c, env.maze, given=False).ppo) for c in (cpu, gpu)]
        around = f"open, {check['length_m']:.1f} m" if check["open"] else (
            f"closed at {check['closed_at']}")
        out.append(f"| `{name}` | {env.maze.route_length(safe=True):.0f} | "
                   f"{env.episode_length:,} | {steps[0]} | {steps[1]} | {around} |")
    return out


def main(argv: list[str] | None = None) -> int:
    p = tools.Parser("maze_budgets", description=__doc__.splitlines()[0])
    p.parse_args(argv)
    from envs.maze import SUITE

    print("| maze | safe route (m, cell to cell) | time limit (steps) | CPU budget (env steps) | "
          "GPU budget (env steps) | route check, oracle filter |")
    print("|---|---|---|---|---|---|")
    for line in rows(list(dict.fromkeys(["default", "tiny", *SUITE, "large"]))):
        print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
