"""The tools beside the trainer: the jobs runner and the results pages' makers."""

import os
import tarfile

import pytest

from brax_safe.tools import jobs


def test_the_jobs_runner_runs_every_line_a_few_at_a_time_and_archives_the_results(
        tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    lines = ["# a comment, skipped", ""]
    for i in range(4):
        lines.append(f"mkdir -p runs/batch/r{i} && echo '{{\"i\": {i}}}' > runs/batch/r{i}/"
                     f"summary.json && echo junk > runs/batch/r{i}/big.bin")
    lines.append("exit 3")
    lines.append("sleep 0.2 && sleep 31.25 && touch late")  # past --limit: stopped whole
    lines.append("echo named --run_dir runs/batch/n_s0")  # its log is named after its run
    (tmp_path / "jobs.txt").write_text("\n".join(lines) + "\n")
    assert jobs.read_jobs("jobs.txt") == lines[2:]
    out = tmp_path / "out"
    assert jobs.main(["jobs.txt", "--parallel", "2", "--limit", "3", "--out", str(out)]) == 1
    with tarfile.open(out / "batch.tar.gz") as tar:
        names = set(tar.getnames())
    assert {f"runs/batch/r{i}/summary.json" for i in range(4)} <= names
    assert not any(n.endswith("big.bin") for n in names)  # only the small files come back
    assert "runs/batch/_logs/machine.txt" in names  # what ran it: GPU or not, versions
    machine = (tmp_path / "runs/batch/_logs/machine.txt").read_text()
    assert "CPUs" in machine and "jax" in machine
    status = (tmp_path / "runs/batch/_logs/status.txt").read_text().splitlines()
    assert len(status) == 7 and sum("rc=3" in s for s in status) == 1
    assert sum("rc=124" in s for s in status) == 1
    import subprocess

    # The shell's child went with it (a shell alone stopped would leave it running).
    assert subprocess.run(["pgrep", "-f", "sleep 31.25"], capture_output=True).returncode == 1
    assert os.path.isfile(tmp_path / "runs/batch/_logs/job5.log")
    assert "named" in (tmp_path / "runs/batch/_logs/n_s0.log").read_text()
    # A second try of a run (as a refused or resumed one) keeps the first one's log.
    (tmp_path / "again.txt").write_text("echo twice --run_dir runs/batch/n_s0\n")
    assert jobs.main(["again.txt", "--parallel", "1", "--out", str(out)]) == 0
    log = (tmp_path / "runs/batch/_logs/n_s0.log").read_text()
    assert log.index("named --run_dir") < log.index("twice --run_dir")


def test_the_jobs_runner_refuses_a_missing_jobs_file_in_one_line(tmp_path, capsys):
    assert jobs.main([str(tmp_path / "nope.txt")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope.txt" in err[0]


def test_the_gym_speed_table_has_a_row_for_each_env_and_writes_its_json(tmp_path, capsys):
    """``python -m brax_safe.tools.gym_speed`` at a tiny size: the single env, both
    Gymnasium forms of it and the batch, each with its own speed (no speed is asserted:
    the table is a benchmark), and bad sizes refused in one line."""
    import json

    from brax_safe.tools import gym_speed

    out = tmp_path / "gym.json"
    assert gym_speed.main(["--maze", "tiny", "--steps", "5", "--repeats", "2", "--batch", "4",
                           "--json", str(out)]) == 0
    table = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| `")]
    rows = json.loads(out.read_text())["rows"]
    assert [r["row"] for r in rows] == ["brax_safe.gym.make", "SafetyGymnasium2Gymnasium",
                                        "gymnasium.make", "brax_safe.gym.make(num_envs=4)"]
    assert len(table) == 4 and [r["envs"] for r in rows] == [1, 1, 1, 4]
    assert all(r["steps_per_s"] > 0 and len(r["rounds"]) == 2 for r in rows)
    assert gym_speed.main(["--steps", "0"]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


@pytest.mark.parametrize("name", ["benchmark", "budget_curve", "experiments", "filter_audit",
                                  "gym_speed", "jobs", "layer_costs", "maze_budgets",
                                  "maze_gen", "maze_speed", "render", "safe_default",
                                  "safety_report",
                                  "segment", "speed_report", "startup_timing"])
def test_every_tool_words_a_bad_flag_as_train_py_does(name, capsys):
    """One line, ``python -m brax_safe.tools.<name>: error: ...``, exit 2: no usage block."""
    import importlib

    tool = importlib.import_module(f"brax_safe.tools.{name}")
    with pytest.raises(SystemExit) as e:
        code = tool.main(["run", "--no_such_flag"] if name == "experiments" else
                         ["--no_such_flag"])
        raise SystemExit(code)
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1, err
    assert err[0].startswith(f"python -m brax_safe.tools.{name}: error: "), err


def test_the_maze_speed_table_has_both_wall_models_for_each_generated_size(tmp_path, capsys):
    """``python -m brax_safe.tools.maze_speed`` at a tiny size: the default maze, then each
    generated maze with every box and with the local boxes (no speed asserted: a
    benchmark); a maze it cannot make is one line."""
    import json

    from brax_safe.tools import maze_speed

    out = tmp_path / "speed.json"
    assert maze_speed.main(["--sizes", "9x7", "--num_envs", "2", "--steps", "3",
                            "--repeats", "1", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [(r["maze"], r["walls"]) for r in rows] == [
        ("default", "every box"), ("gen:1:9x7", "every box"), ("gen:1:9x7", "4 local boxes")]
    assert all(r["steps_per_s"] > 0 for r in rows)
    assert len([line for line in capsys.readouterr().out.splitlines()
                if line.startswith("| `")]) == 3
    assert maze_speed.main(["--sizes", "2x2", "--steps", "1", "--repeats", "1"]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_the_startup_timing_names_each_import_the_devices_and_the_figures(capsys):
    """The table a user reads to see where a run's fixed seconds go: every step once, in
    train.py's order, each a non-negative number of seconds; the child's whole time holds
    its imports."""
    from brax_safe.tools import startup_timing

    assert startup_timing.main(["--episodes", "4", "--steps", "20"]) == 0
    rows = [r.split(" | ") for r in capsys.readouterr().out.strip().splitlines()[2:]]
    got = {name.strip("| "): float(s.strip("| ")) for name, s in rows}
    names = list(got)
    assert names[:5] == ["import jax", "jax's devices (the backend's start)",
                         "import mujoco.mjx", "import brax's PPO",
                         "import brax_safe.cli (the rest)"]
    assert "the GIF" in names and any(n.startswith("the animation's") for n in names)
    assert min(got.values()) >= 0
    whole = got["the whole child, its interpreter's start included"]
    assert whole >= sum(got[n] for n in names[:5]) - 0.05


def test_layer_costs_times_a_refit_alone_for_each_batch(tmp_path, capsys):
    """``--refit_batch``: a refit's own row per batch size (what CPU mode's refit costs is
    read off it), beside no stack row when ``--what`` names none."""
    import json

    from brax_safe.tools import layer_costs

    out = tmp_path / "costs.json"
    assert layer_costs.main(["--what", "--refit_batch", "8", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [(r["what"], r["batch"]) for r in rows] == [("refit", 8)]
    assert rows[0]["ms_per_refit"] > 0 and rows[0]["refit_steps"] == 200
    printed = capsys.readouterr().out.splitlines()
    assert printed[-1].split()[0] == "8" and float(printed[-1].split()[-1]) > 0
