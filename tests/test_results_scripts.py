"""The scripts beside the results they made still run against this code.

Each script in ``results/`` is loaded as a module here (its imports and definitions run
against today's ``brax_safe``), and the ones with a command line answer ``--help``. What
they compute is checked by the tests of the modules they call; running them whole takes
minutes of training or writes the committed figures, so it is not done here.
"""

import ast
import dataclasses
import pathlib
import runpy
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
SCRIPTS = sorted(p.relative_to(ROOT).as_posix() for p in (ROOT / "results").rglob("*.py"))
#: The scripts with an argparse command line (read from sys.argv).
HELP = {"results/safety/shield_coverage.py", "results/shield/budget_curve.py"}


def test_every_script_in_results_is_listed_here():
    assert SCRIPTS, "no scripts found"
    assert set(HELP) <= set(SCRIPTS)


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_results_script_loads_and_answers_help(script, monkeypatch, capsys):
    ns = runpy.run_path(str(ROOT / script), run_name="results_script")
    assert callable(ns.get("main")), f"{script} has no main()"
    if script in HELP:
        monkeypatch.setattr(sys, "argv", [script, "--help"])
        with pytest.raises(SystemExit) as stop:
            ns["main"]()
        assert stop.value.code == 0
        assert "usage:" in capsys.readouterr().out


def test_the_shell_script_parses_and_what_it_changes_still_exists():
    """diag_oracle_regression.sh reruns two oracle runs with one constant of the filter
    changed each: its syntax holds, and the names it changes are still there."""
    from brax_safe import safety_filter as sf

    sh = ROOT / "results/safety/diag_oracle_regression.sh"
    assert subprocess.run(["bash", "-n", str(sh)]).returncode == 0
    text = sh.read_text()
    for code in text.split('python3 -c "')[1:]:
        ast.parse(code.split('" &')[0])  # each embedded program is valid Python
    assert isinstance(sf.IMPROVE, float)
    assert "substeps" in {f.name for f in dataclasses.fields(sf.PointModel)}
    assert hasattr(sf.PointModel.from_mj_model, "__func__")  # a classmethod, as it patches


@pytest.mark.parametrize("script", ["results/mazes/make_report.py",
                                    "results/mazes/eval_settings.py"])
def test_the_maze_tables_are_what_their_scripts_make_of_the_committed_runs(script, capsys):
    """results/mazes/README.md's tables come from the committed runs: every line the
    script prints is in the README as it prints it."""
    ns = runpy.run_path(str(ROOT / script), run_name="results_script")
    ns["main"]()
    printed = [line for line in capsys.readouterr().out.splitlines() if line.strip()]
    readme = (ROOT / "results/mazes/README.md").read_text().splitlines()
    missing = [line for line in printed if line not in readme]
    assert len(printed) > 3 and not missing, missing[:3]
