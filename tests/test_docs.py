"""Every code block of README.md and docs/ runs as written in a test, or says why not.

``BLOCKS`` names each fenced block by its page, its place among the page's blocks and its
first line, and the test that runs it (which reads it from the page) or why it is not
run. A new block, a moved one or a stale entry fails the first test. The blocks no other
file runs are run here: the gym page's loops, the physics page's env, the maze files,
and the shell commands, parsed by the CLI they call (their runs take minutes to hours:
the tiny runs of test_cli_run, test_shield and test_experiments go through the same
flags).
"""

import os
import re
import shlex

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PAGES = ["README.md", *sorted(os.path.join("docs", p) for p in os.listdir(
    os.path.join(ROOT, "docs")) if p.endswith(".md"))]
HERE = "test_docs.py"

#: (page, index among its blocks) -> (first line, the test that runs it, or "not run: why")
BLOCKS = {
    ("README.md", 0): ("python3 -m pip install -e . && python3 train.py",
                       "test_ci.py::test_readme_first_command_installs_and_runs_train_py"),
    ("README.md", 1): ('python3 -m pip install -e ".[test]" && python3 -m pytest -q tests',
                       "test_ci.py::test_ci_runs_the_readme_test_command"),
    ("README.md", 2): ("import jax, brax_safe",
                       "test_user_api.py::test_the_readme_policy_loop_runs_as_written_and_tells"
                       "_the_truth"),
    ("README.md", 3): ("1 1 1 1 1 1 1 1", f"{HERE}::test_the_maze_files_load_as_drawn"),
    ("README.md", 4): ("python3 train.py", f"{HERE}::test_every_shell_command_parses"),
    ("docs/checkpoints.md", 0): ("import numpy as np",
                                 "test_cli_run.py::test_a_checkpoint_reads_back_with_plain_orbax"
                                 "_and_numpy_as_docs_say"),
    ("docs/gym.md", 0): ("import numpy as np", f"{HERE}::test_the_gym_pages_loops_run"),
    ("docs/gym.md", 1): ("import gymnasium", f"{HERE}::test_the_gym_pages_loops_run"),
    ("docs/gym.md", 2): ("import gymnasium",
                         "test_cli_run.py::test_a_trained_policy_drives_the_gymnasium_env_as_it"
                         "_drives_the_brax_env"),
    ("docs/gym.md", 3): ("import torch, brax_safe.gym",
                         "not run: it needs OmniSafe and torch, which the test extra does not "
                         "install (OmniSafe pins gymnasium 0.28 and torch 2.x)"),
    ("docs/method.md", 0): ("python3 train.py --stage shield --maze default",
                            f"{HERE}::test_every_shell_command_parses"),
    ("docs/method.md", 1): ("python3 -m brax_safe.tools.experiments run --out runs/paper/ppo "
                            "--mazes default large \\",
                            f"{HERE}::test_every_shell_command_parses"),
    ("docs/physics.md", 0): ("import brax.envs, envs", f"{HERE}::test_the_physics_pages_env"),
    ("docs/physics.md", 1): ("1 1 1 1 1 1 1 1", f"{HERE}::test_the_maze_files_load_as_drawn"),
}


def blocks(page: str) -> list[tuple[str, str]]:
    """The page's fenced blocks, ``(language, text)``, in order."""
    text = open(os.path.join(ROOT, page)).read()
    return re.findall(r"^```(\w*)\n(.*?)^```", text, flags=re.S | re.M)


def block(page: str, i: int) -> str:
    return blocks(page)[i][1]


def test_every_block_is_run_by_a_test_or_says_why_not():
    found = {(page, i): text.splitlines()[0].strip()
             for page in PAGES for i, (_, text) in enumerate(blocks(page))}
    assert set(found) == set(BLOCKS), (set(found) ^ set(BLOCKS))
    for key, (first, how) in BLOCKS.items():
        assert found[key].startswith(first.split("  ")[0].strip()), (key, found[key])
        if how.startswith("not run: "):
            assert len(how) > 30, key  # a reason, not a mark
            continue
        name, test = how.split("::")
        source = open(os.path.join(ROOT, "tests", name)).read()
        body = source.split(f"def {test}(", 1)
        assert len(body) == 2, how  # the test is there
        # ... and reads the block from its page (its name, or this file's helper).
        page = os.path.basename(key[0])
        assert page in body[1].split("\ndef ")[0] or name == HERE, how


def test_the_maze_files_load_as_drawn(tmp_path):
    """The README's and the physics page's maze file, as a user saves it: R, G and four
    holes in the middle, as the text around it says."""
    from envs.maze import load_maze

    for page, i in (("README.md", 3), ("docs/physics.md", 1)):
        path = tmp_path / "my_maze.txt"
        path.write_text(block(page, i))
        maze = load_maze(str(path))
        assert len(maze.hole_centers) == 4 and maze.source == str(path), page


def _shell_commands():
    for page in PAGES:
        for lang, text in blocks(page):
            if lang != "bash":
                continue
            for line in text.replace("\\\n", " ").splitlines():
                line = line.split("#")[0].strip()
                for cmd in line.split("&&"):
                    yield page, shlex.split(cmd)


def test_every_shell_command_parses(capsys):
    """Each train.py and experiments command of a bash block, parsed by the CLI it calls,
    its settings checked on this machine's defaults (a resume's and --eval_only's folder
    aside: they read a run's own config.json)."""
    from brax_safe import cli
    from brax_safe import config as C
    from brax_safe.tools import experiments

    seen = {"train.py": 0, "experiments": 0}
    for page, argv in _shell_commands():
        if argv[:2] == ["python3", "train.py"]:
            seen["train.py"] += 1
            args = argv[2:]
            given, ns = cli.parse_flags(args)
            if not (ns.resume or ns.eval_only):
                cfg, _ = cli._config(args)
                C.resolve(cfg, "cpu")
            else:
                assert ns.run_dir == "runs/<run>", (page, argv)
        elif argv[:3] == ["python3", "-m", "brax_safe.tools.experiments"]:
            seen["experiments"] += 1
            if argv[3] != "run":
                continue
            cut = argv.index("--") if "--" in argv else len(argv)
            args = experiments.parser().parse_args(argv[3:cut])
            assert experiments.grid_runs(args), argv
            given, _ = cli.parse_flags(argv[cut + 1:])
            C.resolve(C.DEFAULTS.replace(**given), "gpu")
        else:
            assert argv[0] == "python3" and argv[1:4] in (["-m", "pip", "install"],
                                                          ["-m", "pytest", "-q"]), argv
    assert seen["train.py"] >= 10 and seen["experiments"] >= 4, seen


def test_the_physics_pages_env():
    names = {}
    exec(compile(block("docs/physics.md", 0), "docs/physics.md", "exec"), names)
    env = names["env"]
    assert env.observation_size == 9 and env.action_size == 2


def test_the_gym_pages_loops_run(capsys):
    """The gym page's first two blocks as written: an episode of random actions on
    ``corridor`` that prints its own return, cost and end; Gymnasium's checker on the
    plain adapter, and the cost in ``info``."""
    pytest.importorskip("gymnasium")
    names = {}
    exec(compile(block("docs/gym.md", 0), "docs/gym.md", "exec"), names)
    said = capsys.readouterr().out.strip().splitlines()[-1]
    assert said == (f"return {names['ep_ret']:.2f}, cost {names['ep_cost']:.0f}, "
                    f"reached the goal: {names['info']['success']}")
    assert names["terminated"] or names["truncated"]
    exec(compile(block("docs/gym.md", 1), "docs/gym.md", "exec"), {})
    assert capsys.readouterr().out.strip().splitlines()[-1] in ("0.0", "1.0")
