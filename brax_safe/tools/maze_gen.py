"""A generated maze as a map file: ``python -m brax_safe.tools.maze_gen SEED [--size WxH]``.

Prints the map of ``--maze gen:SEED`` (``envs.maze_gen``) to stdout, checked as
``train.py`` checks a maze file (``envs.maze.parse_maze``), so that ``> my.txt`` gives a
file to edit and train on with ``--maze my.txt``.
"""

from __future__ import annotations

import sys

from brax_safe import tools


def main(argv: list[str] | None = None) -> int:
    p = tools.Parser("maze_gen", description=__doc__.splitlines()[0].split(": ", 1)[1],
                                allow_abbrev=False)
    p.add_argument("seed", type=int, help="the maze's seed (>= 0)")
    p.add_argument("--size", default=None,
                   help="WxH cells, walls included, odd (default: drawn from the seed)")
    a = p.parse_args(argv)
    from envs import maze_gen
    from envs.maze import MazeError, parse_maze

    spec = f"gen:{a.seed}" + (f":{a.size}" if a.size else "")
    try:
        if a.seed < 0:
            raise ValueError("the seed must be >= 0")
        text = maze_gen.generate(spec)
        maze = parse_maze(text, source=spec)
    except (ValueError, MazeError) as e:
        print(f"python -m brax_safe.tools.maze_gen: error: {e}", file=sys.stderr)
        return 2
    sys.stdout.write(text)
    route = maze.distance_field().lookup(__import__("numpy").asarray(maze.start_xy)[None])
    print(f"# route from R to G: {float(route[0]):.1f} m", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
