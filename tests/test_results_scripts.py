"""results/ holds data and pages; what made them is in ``brax_safe/tools``, and what is
committed to run next still runs against this code."""

import functools
import json
import pathlib
import re
import shlex

import pytest

from brax_safe import cli
from brax_safe import config as C
from brax_safe.tools import jobs, maze_eval_settings, maze_report

ROOT = pathlib.Path(__file__).resolve().parent.parent
JOBS = sorted(p for p in (ROOT / "results").rglob("*.txt")
              if jobs.read_jobs(str(p)) and any("train.py" in j for j in jobs.read_jobs(str(p))))


def test_results_holds_no_code_and_no_folder_named_by_a_commit():
    code = [p for p in (ROOT / "results").rglob("*") if p.suffix in (".py", ".sh")]
    by_commit = [p for p in (ROOT / "results").rglob("*")
                 if p.is_dir() and re.search(r"(^|_)[0-9a-f]{7,}$", p.name)]
    assert not code and not by_commit, (code[:3], by_commit[:3])


def _train_args(path):
    """Each ``train.py`` line's arguments, ``(line, args)``."""
    for line in jobs.read_jobs(str(path)):
        if "train.py" not in line:
            continue
        lex = shlex.shlex(line.replace("$s", "0"), posix=True, punctuation_chars=True)
        lex.wordchars += ":"  # `--maze gen:9` is one word
        words = list(lex)  # `$s`: a `for s in ...` loop's seed
        args = words[words.index("train.py") + 1:]
        end = next((i for i, w in enumerate(args) if set(w) <= set(";&|<>")), len(args))
        yield line, args[:end - 1] if end < len(args) and args[end - 1] == "2" else args[:end]


@functools.cache
def _run_dirs(path) -> frozenset:
    """The run folders a jobs file's lines name."""
    return frozenset(cli.parse_flags(args)[1].run_dir for _, args in _train_args(path))


@pytest.mark.parametrize("path", JOBS, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_train_line_of_a_committed_jobs_file_is_a_config_train_py_accepts(path):
    """A jobs file waits for a GPU that may come in another session: a flag renamed since
    it was written would cost that session a call. A ``--resume`` or ``--eval_only`` line
    reads a run folder: an earlier line of the same file must make it (or, on the CPU, a
    run of another committed jobs file: a ``cpu_jobs/`` file's), and its flags must be ones
    that mode may change."""
    made = set()
    elsewhere = set() if "cpu_jobs" not in path.parts else {
        d for other in JOBS if other != path for d in _run_dirs(other)}
    for line, args in _train_args(path):
        given, ns = cli.parse_flags(args)
        if ns.resume or ns.eval_only:
            assert ns.run_dir in made | elsewhere, (line, "reads a run folder no line makes")
            may = C.EVAL_MAY_CHANGE if ns.eval_only else C.RESUME_MAY_CHANGE
            assert set(given) - {"run_dir"} <= set(may), line
            continue
        cfg, _ = cli._config(args)
        C.resolve(cfg, "gpu")
        made.add(ns.run_dir)


@pytest.mark.parametrize("tool", [maze_report, maze_eval_settings])
def test_the_maze_tables_are_what_their_tools_make_of_the_committed_runs(
        tool, capsys, monkeypatch):
    """results/mazes/README.md's tables come from the committed runs: every line the tool
    prints is in the README as it prints it."""
    monkeypatch.chdir(ROOT)
    tool.main()
    printed = [line for line in capsys.readouterr().out.splitlines() if line.strip()]
    readme = (ROOT / "results/mazes/README.md").read_text().splitlines()
    missing = [line for line in printed if line not in readme]
    assert len(printed) > 3 and not missing, missing[:3]


@pytest.mark.parametrize("maze", sorted(maze_report.LONE))
def test_each_lone_rerun_repeats_its_twins_evals_step_for_step(maze):
    """The table's lone wall times stand for the runs they repeat: the same command, alone
    on the machine, gave the same periodic evals, final eval and holes to learn."""
    lone, twin = (ROOT / p for p in maze_report.lone_pair(maze))

    def evals(run):
        rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
        s = json.loads((run / "summary.json").read_text())
        return ([(r["step"], r["eval/episode_task_return"], r["eval/success_rate"])
                 for r in rows],
                s["eval"]["success_rate"], s["eval"]["task_return"],
                s["accounting"]["holes_to_learn"])

    assert evals(lone) == evals(twin)
    cfg = [json.loads((run / "config.json").read_text())["config"] for run in (lone, twin)]
    assert len({(c["env"]["maze"], c["run"]["seed"]) for c in cfg}) == 1


def test_the_table_reads_a_longer_eval_only_of_the_final_checkpoint_with_the_runs_settings(
        tmp_path):
    """The 256-episode ``--eval_only`` of a run's final checkpoint stands for its final eval
    at the bar; one of another step, another seed or another eval policy does not."""
    summary = {"final_step": 100, "seed": 1, "filter_fallback": "nearest",
               "deterministic_eval": False}
    settings = {k: summary[k] for k in ("seed", "filter_fallback", "deterministic_eval")}

    def write(name, episodes=256, **change):
        (tmp_path / name).write_text(json.dumps(
            {"num_episodes": episodes, "success_rate": 0.5, "settings": {**settings, **change}}))

    write("eval-100.json", deterministic_eval=True)
    write("eval-50.json")
    write("eval-1000.json")  # another step that begins with the final one's digits
    write("eval-100.1.json", episodes=64)
    assert maze_report.long_eval(str(tmp_path), summary) is None
    write("eval-100.2.json")
    assert maze_report.long_eval(str(tmp_path), summary)["num_episodes"] == 256


def test_the_table_reads_the_checkpoint_a_run_hands_over(tmp_path):
    """At today's ``--policy_checkpoint best`` the table's bar reads the kept checkpoint:
    the summary's where it names one, else the best periodic eval of the committed
    history (a run of before 2026-12-24); its longer eval is that checkpoint's."""
    rows = [{"step": 0, "eval/success_rate": 0.0, "eval/episode_cost": 0.0},
            {"step": 50, "eval/success_rate": 0.97, "eval/episode_cost": 0.0},
            {"step": 100, "eval/success_rate": 0.88, "eval/episode_cost": 0.0}]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    summary = {"final_step": 100, "seed": 0, "filter_fallback": "nearest",
               "deterministic_eval": False, "lagrange": None}
    assert maze_report.kept_checkpoint(str(tmp_path), summary) == 50
    assert maze_report.kept_checkpoint(
        str(tmp_path), {**summary, "policy": {"checkpoint_step": 100}}) == 100
    settings = {k: summary[k] for k in ("seed", "filter_fallback", "deterministic_eval")}
    (tmp_path / "eval-50.json").write_text(json.dumps(
        {"num_episodes": 256, "success_rate": 0.95, "settings": settings}))
    assert maze_report.long_eval(str(tmp_path), summary, 50)["success_rate"] == 0.95
    assert maze_report.long_eval(str(tmp_path), summary) is None  # the final one's: none
