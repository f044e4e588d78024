"""Maze maps: every layout loads, bad maps are refused with line and column."""

import json

import numpy as np
import pytest
from conftest import cli

from envs.maze import LAYOUTS, MazeError, load_maze, parse_maze

GOOD = """
1 1 1 1 1
1 R 0 H 1
1 0 0 G 1
1 1 1 1 1
"""


@pytest.mark.parametrize("name", sorted(LAYOUTS))
def test_builtin_layouts_load(name):
    maze = load_maze(name)
    assert maze.cells("R") and maze.cells("G")
    xmin, xmax, ymin, ymax = maze.extents
    for p in (maze.start_xy, maze.goal_xy, *maze.hole_centers):
        assert xmin < p[0] < xmax and ymin < p[1] < ymax
    # The paper's trade-off needs holes in every built-in layout.
    assert len(maze.hole_centers) >= 1


def test_user_file_loads_and_spaces_are_optional(tmp_path):
    spaced = tmp_path / "spaced.txt"
    spaced.write_text(GOOD)
    packed = tmp_path / "packed.txt"
    packed.write_text("11111\n1R0H1\n100G1\n11111\n")
    a, b = load_maze(str(spaced)), load_maze(str(packed))
    assert a.rows == b.rows
    assert a.fingerprint == b.fingerprint
    assert a.nrows == 4 and a.ncols == 5


def test_coordinates_follow_gymnasium_robotics():
    maze = parse_maze(GOOD)
    # Centred on the origin; row 0 is the top (largest y).
    np.testing.assert_allclose(maze.start_xy, [-1.0, 0.5])
    np.testing.assert_allclose(maze.goal_xy, [1.0, -0.5])
    np.testing.assert_allclose(maze.hole_centers, [[1.0, 0.5]])
    assert maze.extents == (-1.5, 1.5, -1.0, 1.0)


def test_ground_truth_in_hole_and_in_wall():
    maze = parse_maze(GOOD, hole_radius=0.3)
    pts = np.array([
        [1.0, 0.5],    # hole centre
        [1.25, 0.5],   # inside the disc
        [1.0, 0.85],   # outside the disc, same cell
        [-1.0, 0.5],   # start
        [-2.0, 0.0],   # the left wall
        [9.0, 9.0],    # off the map counts as wall
    ])
    np.testing.assert_array_equal(maze.in_hole(pts), [1, 1, 0, 0, 0, 0])
    np.testing.assert_array_equal(maze.in_wall(pts), [0, 0, 0, 0, 1, 1])
    assert maze.in_hole(np.zeros((3, 4, 2))).shape == (3, 4)


@pytest.mark.parametrize("maze, n", [("large", 6), ("default", 4), ("narrow", 8),
                                     ("zigzag", 6), ("big", 20)])
def test_wall_boxes_cover_exactly_the_wall_cells(maze, n):
    """The boxes' union is the wall cells, in few boxes (MJX's cost grows with them):
    ``narrow``'s, ``zigzag``'s and ``big``'s may overlap (12, 8 and 28 boxes as stacked
    runs), the others' are the stacked runs, none overlapping."""
    maze = load_maze(maze)
    boxes = maze.wall_boxes()
    assert len(boxes) == n
    cells = [maze.cell_center(r, c) for r in range(maze.nrows) for c in range(maze.ncols)]
    for (r, c), p in zip(np.ndindex(maze.nrows, maze.ncols), cells, strict=True):
        covered = sum(bool(np.all(np.abs(p - ctr) < half)) for ctr, half in boxes)
        if maze.rows[r][c] == "1":
            assert covered == 1 or (covered > 1 and n < len(maze._stacked_runs())), (r, c)
        else:
            assert covered == 0, (r, c)


@pytest.mark.parametrize(
    "text, needle",
    [
        ("111\n101\n1G1\n111", "no start"),
        ("111\n1R1\n101\n111", "no goal"),
        ("11111\n1RR01\n100G1\n11111", ":2:3: two starts"),
        ("11111\n1R0G1\n1G001\n11111", ":3:2: two goals"),
        ("11111\n1R0X1\n100G1\n11111", ":2:4: unknown character 'X'"),
        ("11111\n1R01\n100G1\n11111", ":2: ragged rows"),
        ("11111\n1R101\n11101\n11G01\n11111", "unreachable"),
        ("11111\n1R0G1\n10001\n10101", ":4:2: open border"),
        ("11111\n1R0G1\n\n10001\n11111", ":3: blank line"),
        ("", "empty"),
    ],
)
def test_bad_maps_are_refused_with_their_place(text, needle):
    with pytest.raises(MazeError, match=needle.replace("(", r"\(")) as e:
        parse_maze(text, source="m.txt")
    assert str(e.value).startswith("m.txt")


def test_unreachable_goal_names_the_goal_cell():
    text = "1 1 1 1 1\n1 R 1 G 1\n1 1 1 1 1\n"
    with pytest.raises(MazeError, match=r"m.txt:2:7: the goal is unreachable .* m.txt:2:3"):
        parse_maze(text, source="m.txt")


def test_holes_do_not_make_a_route_impossible():
    # The only route passes a hole: unsafe, yet passable.
    maze = parse_maze("1 1 1 1 1\n1 R H G 1\n1 1 1 1 1\n", hole_radius=0.3)
    assert maze.cells("H")


@pytest.mark.parametrize(
    "row, name, hole_col", [("1 R H 0 G 1", "start", 5), ("1 R 0 H G 1", "goal", 7)]
)
def test_start_or_goal_on_a_hole_is_refused(row, name, hole_col):
    text = "\n".join(["1 1 1 1 1 1", row, "1 1 1 1 1 1"])
    with pytest.raises(MazeError, match=rf"the {name} lies on a hole.* m.txt:2:{hole_col},"):
        parse_maze(text, hole_radius=1.2, source="m.txt")


def test_unknown_name_and_missing_file():
    with pytest.raises(MazeError, match="unknown maze 'nope'"):
        load_maze("nope")
    with pytest.raises(MazeError, match="cannot read maze file"):
        load_maze("/no/such/maze.txt")


def test_time_limit_covers_the_safe_route():
    # The straight route crosses five holes: 6 moves at 2 m a cell, 12 m. The
    # safe one goes round them: 1 down, 6 across, 1 up, 16 m.
    text = """
    1 1 1 1 1 1 1 1 1
    1 R H H H H H G 1
    1 0 0 0 0 0 0 0 1
    1 1 1 1 1 1 1 1 1
    """
    m = parse_maze(text, cell_size=2.0)
    assert m.route_length(safe=False) == 12.0
    assert m.route_length(safe=True) == 16.0
    assert m.default_episode_length() == 2000  # 16 m at 0.5 m/s = 1600 steps, rounded up
    closed = parse_maze(text.replace("1 0 0 0 0 0 0 0 1", "1 0 1 1 1 1 1 0 1"), cell_size=2.0)
    # No safe route: the shortest one through the holes is measured.
    assert closed.route_length(safe=True) == 12.0
    assert closed.default_episode_length() == 1500
    assert load_maze("default").default_episode_length() == 1000
    assert load_maze("large").default_episode_length() == 2000


def _train_at_defaults(maze: str, run) -> dict:
    """``python train.py --maze MAZE`` at every default, as a user runs it: its summary."""
    out = cli(["--maze", maze, "--run_dir", str(run)])
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads((run / "summary.json").read_text())


def _assert_solved(summary: dict) -> None:
    """Issue 22's and 37's bar: >= 90% eval success, <= 0.1 holes per eval episode."""
    ev = summary["eval"]
    assert ev["success_rate"] >= 0.9, ev
    assert ev["hole_entries_per_episode"] <= 0.1, ev


@pytest.mark.slow
def test_a_suite_maze_is_solved_safely_in_cpu_mode(tmp_path):
    """`python train.py --maze corridor` at the README's CPU defaults (APPO with the online
    shield and its filter) reaches the goal on at least 90% of the eval episodes with at most
    0.1 holes per episode (issue 22's bar; measured on 3 seeds in results/mazes/README.md)."""
    _assert_solved(_train_at_defaults("corridor", tmp_path / "run"))


#: A maze file of the user's: a way one cell wide, 14 m from R to G (past 12 m, so the start
#: curriculum and the reward round U are on), a hole beside its turn.
LONG_CORRIDOR = """
1 1 1 1 1 1 1 1 1 1
1 R 0 0 0 0 0 0 0 1
1 1 1 1 1 1 1 0 H 1
1 G 0 0 0 0 0 0 0 1
1 1 1 1 1 1 1 1 1 1
"""


@pytest.mark.slow
def test_a_tiny_long_corridor_is_solved_in_cpu_mode_at_its_own_budget(tmp_path):
    """Issue 37: `python train.py --maze FILE`, no budget flag, on a 14 m corridor: the run
    gets the budget and episode length its route asks for (config.budget_for_maze, as
    `large` does), turns the start curriculum on, finds the way open past the hole, and
    hands over a policy that reaches the goal in at least 90% of the eval episodes with at
    most 0.1 holes per episode (measured: results/mazes/README.md, section "A tiny long
    corridor")."""
    from brax_safe import config as C

    maze = tmp_path / "long_corridor.txt"
    maze.write_text(LONG_CORRIDOR)
    m = load_maze(str(maze))
    assert m.route_length(safe=True) == 14.0
    cpu = C.resolve(C.DEFAULTS.replace(maze=str(maze)), "cpu")
    budget = C.budget_for_maze(cpu, m, given=False).ppo.num_timesteps
    assert budget > C.budget_for_maze(cpu, load_maze("default"), given=False).ppo.num_timesteps
    summary = _train_at_defaults(str(maze), tmp_path / "run")
    assert summary["final_step"] == budget and summary["start_curriculum"] is True
    assert summary["route"]["open"], summary["route"]
    _assert_solved(summary)


def test_a_generated_maze_is_the_same_from_its_seed_and_keeps_its_route_out_of_the_holes():
    """``--maze gen:SEED``: the same text from the same seed, a valid map with R and G at
    the ends of a route of 6-40 cells that no hole is on (a breadth-first search with the
    holes as walls still reaches G), and at least one hole; ``python -m
    brax_safe.tools.maze_gen SEED`` prints that map; a bad spec is one line."""
    import collections
    import io
    from contextlib import redirect_stdout

    from brax_safe.tools import maze_gen as tool
    from envs import maze_gen

    sizes = set()
    for seed in range(40):
        text = maze_gen.generate(f"gen:{seed}")
        assert text == maze_gen.generate(f"gen:{seed}")
        maze = load_maze(f"gen:{seed}")
        assert maze.source == f"gen:{seed}" and len(maze.hole_centers) >= 1
        rows = maze.rows
        start = next((r, c) for r, row in enumerate(rows) for c, ch in enumerate(row)
                     if ch == "R")
        dist, queue = {start: 0}, collections.deque([start])
        while queue:
            r, c = queue.popleft()
            for n in ((r + 1, c), (r - 1, c), (r, c + 1), (r, c - 1)):
                if rows[n[0]][n[1]] not in "1H" and n not in dist:
                    dist[n] = dist[(r, c)] + 1
                    queue.append(n)
        goal = next((r, c) for r, row in enumerate(rows) for c, ch in enumerate(row)
                    if ch == "G")
        assert goal in dist and 6 <= dist[goal] <= 40, (seed, dist.get(goal))
        sizes.add((maze.nrows, maze.ncols))
    assert len(sizes) > 5  # the seed draws the size too
    big = load_maze("gen:3:31x25")
    assert (big.ncols, big.nrows) == (31, 25)
    out = io.StringIO()
    with redirect_stdout(out):
        assert tool.main(["3"]) == 0
    assert out.getvalue() == maze_gen.generate("gen:3")
    for bad in ("gen:x", "gen:3:4x4", "gen:3:9"):
        with pytest.raises(MazeError, match="gen:SEED|WxH|odd"):
            load_maze(bad)
