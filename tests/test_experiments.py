"""The experiment grid and its report: the table over seeds, the figures, bad input.

The report is checked on run folders written here (no training), with
numbers chosen so that the expected means and deviations are known.
"""

import json
import os

import numpy as np
import pytest

from brax_safe import tensorboard as tb
from brax_safe.plots import plot_trajectories
from brax_safe.tools import experiments
from envs.maze import load_maze


def _fake_run(root, maze, shaping, seed, success, holes, train_holes, first90=None,
              form="odds", alpha=0.1, cap=1.0):
    name = experiments.run_name(maze, shaping, seed, form, alpha, cap)
    d = os.path.join(root, name)
    os.makedirs(d)
    summary = {
        "command": f"python train.py --maze {maze} --shaping {shaping} --seed {seed}",
        "maze": maze, "reward": "geodesic", "shaping": shaping, "alpha": alpha,
        "cost_form": form, "seed": seed,
        "max_cost": cap,
        "eval": {"success_rate": success, "hole_entries_per_episode": holes,
                 "task_return": 10 * success},
        "training": {"hole_entries_total": train_holes, "env_steps_per_s": 1000.0},
        "first_90pct_success": first90,
        "device": {"platform": "cpu", "device_kind": "cpu", "device_count": 1},
        "versions": {"python": "3", "jax": "0", "brax": "0.14.2"},
    }
    with open(os.path.join(d, "summary.json"), "w") as f:
        json.dump(summary, f)
    with open(os.path.join(d, "metrics.jsonl"), "w") as f:
        for step, frac in ((0, 0.0), (100, 0.5), (200, 1.0)):
            f.write(json.dumps({"step": step, "wall_s": step / 10,
                                tb.EVAL_SUCCESS: success * frac,
                                tb.EVAL_HOLE_ENTRIES: holes * frac,
                                tb.TRAIN_COST_TOTAL: train_holes * frac}) + "\n")
    plot_trajectories(load_maze(maze), [np.zeros((3, 2))], os.path.join(d, "trajectories.png"),
                      title=name)
    return d


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    root = tmp_path_factory.mktemp("grid")
    out = tmp_path_factory.mktemp("results")
    for seed, (s, h, t) in enumerate([(1.0, 0.0, 100), (0.8, 0.2, 300)]):
        _fake_run(root, "tiny", "vae", seed, s, h, t, first90={"step": 2e6 * (seed + 1),
                                                                "wall_s": 30.0})
    for seed, (s, h, t) in enumerate([(0.5, 3.0, 1000), (0.7, 1.0, 2000)]):
        _fake_run(root, "tiny", "none", seed, s, h, t)
    os.makedirs(os.path.join(root, "shield-tiny"))  # a shield folder is not a run
    notes = out / "notes.md"
    notes.write_text("# Reading\nthe notes go first")
    rc = experiments.main(["report", "--runs", str(root), "--out", str(out),
                           "--notes", str(notes)])
    assert rc == 0
    return out


def test_report_table_gives_mean_sample_std_and_interval_over_seeds(report):
    text = (report / "README.md").read_text()
    assert text.startswith("# Reading\nthe notes go first")
    main, iqm = text.split("Interquartile means over seeds")
    rows = {line.split(" | ")[0].strip("| "): line.split(" | ")
            for line in main.splitlines() if line.startswith("| ") and "seeds" not in line}
    appo = rows["APPO (odds, alpha 0.1, clip 1)"]
    plain = rows["plain PPO"]
    assert appo[1] == "2" and plain[1] == "2"
    # Two seeds: sd = |a - b| / sqrt(2); the 95% interval is mean +- t(0.975, 1) sd / sqrt(2).
    assert appo[2] == "90.0 ± 14.1 [-37.1, 217.1]"       # success %: 100 and 80
    assert appo[3] == "0.100 ± 0.141 [-1.171, 1.371]"    # eval holes per episode
    assert appo[4] == "200 ± 141 [-1,071, 1,471]"        # holes entered in training
    assert appo[6] == "3.00 ± 1.41 [-9.71, 15.71]"       # M env steps to 90%: 2M and 4M
    assert plain[2] == "60.0 ± 14.1 [-67.1, 187.1]"
    assert plain[4] == "1,500 ± 707 [-4,853, 7,853]"
    assert plain[6] == "-"                   # never reached 90%
    assert "python train.py --maze tiny --shaping none --seed 1" in text
    # rliable's interquartile mean and stratified bootstrap interval: two seeds, so the mean
    # and the range of the resampled means. APPO's holes in training (100, 300) lie wholly
    # below plain PPO's (1000, 2000), but two seeds are too few to call it.
    iq = {line.split(" | ")[0].strip("| "): line.split(" | ")
          for line in iqm.split("## ")[0].splitlines() if line.startswith("| ")
          and not line.startswith(("| row ", "|---"))}
    assert iq["APPO (odds, alpha 0.1, clip 1)"][2] == "90.0 [80.0, 100.0]"
    assert iq["APPO (odds, alpha 0.1, clip 1)"][3] == "200 [100, 300]"
    assert iq["APPO (odds, alpha 0.1, clip 1)"][4] == "fewer than 3 seeds: not said |"
    assert iq["plain PPO"][3] == "1,500 [1,000, 2,000]"


def test_report_draws_curves_and_the_papers_figures(report):
    for name in ("curve_tiny_success.png", "curve_tiny_holes.png",
                 "curve_tiny_training_holes.png", "fig1_tiny.png", "fig3_tiny.png"):
        assert (report / name).stat().st_size > 1000, name
        assert f"({name})" in (report / "README.md").read_text()
    assert (report / "runs" / "tiny-none-s1" / "summary.json").is_file()
    assert (report / "runs" / "tiny-vae-odds-a0.1-c1-s0" / "metrics.jsonl").is_file()
    # The figures' own runs carry their pictures, so the report can be made again from the
    # copies alone.
    assert (report / "runs" / "tiny-vae-odds-a0.1-c1-s0" / "trajectories.png").is_file()


def test_grid_lists_every_run_once_and_plain_ppo_has_no_alpha():
    args = type("A", (), dict(mazes=["default", "large"], shaping=["none", "vae"],
                              seeds=[0, 1], cost_forms=["odds", "inverse"],
                              alphas=[0.1, 1.0], max_costs=[None]))
    names = [r["name"] for r in experiments.grid_runs(args)]
    assert len(names) == len(set(names)) == 2 * (2 + 2 * 2 * 2)
    # Each form gets train.py's default clip for it.
    assert "default-none-s1" in names and "large-vae-inverse-a1-c2-s0" in names
    assert "default-vae-odds-a0.1-c1-s1" in names


def test_finished_runs_are_skipped_not_retrained(tmp_path, capsys):
    _fake_run(tmp_path, "tiny", "none", 0, 1.0, 0.0, 10)
    rc = experiments.main(["run", "--out", str(tmp_path), "--mazes", "tiny", "--shaping",
                           "none", "--seeds", "0"])
    assert rc == 0
    assert "tiny-none-s0: done, skipped" in capsys.readouterr().out


@pytest.mark.parametrize("argv, message", [
    (["run", "--mazes", "nosuchmaze"], "--mazes"),
    (["run", "--alphas", "-1"], "--alphas must be >= 0"),
    (["run", "--max_costs", "0"], "--max_costs must be > 0"),
    (["report", "--runs", "/nonexistent/grid"], "no folder"),
    (["run", "--shaping", "ppo"], "invalid choice"),
])
def test_bad_input_is_one_line_and_exit_2(argv, message, capsys, tmp_path):
    rc = experiments.main(argv + (["--out", str(tmp_path / "o")] if argv[0] == "run" else []))
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_appo_settings_get_their_own_table(tmp_path):
    root, out = tmp_path / "grid", tmp_path / "out"
    for seed in (0, 1):
        _fake_run(root, "tiny", "vae", seed, 1.0, 0.0, 10)
    _fake_run(root, "tiny", "vae", 0, 0.0, 0.0, 1, form="inverse", alpha=1.0, cap=2.0)
    _fake_run(root, "tiny", "none", 0, 1.0, 1.0, 100)
    assert experiments.main(["report", "--runs", str(root), "--out", str(out)]) == 0
    text = (out / "README.md").read_text()
    main, sweep = text.split("APPO over the cost form and alpha")
    assert "APPO (odds, alpha 0.1, clip 1) | 2 |" in main and "inverse" not in main
    assert "APPO (odds, alpha 0.1, clip 1) | 2 |" in sweep
    assert "APPO (inverse, alpha 1, clip 2) | 1 |" in sweep


def test_main_table_shows_train_pydefault_setting(tmp_path):
    root, out = tmp_path / "grid", tmp_path / "out"
    form, alpha, cap = experiments.default_setting()
    for seed in (0, 1):
        _fake_run(root, "tiny", "vae", seed, 0.0, 0.0, 10, form=form, alpha=alpha * 7, cap=cap)
    _fake_run(root, "tiny", "vae", 0, 1.0, 0.0, 5, form=form, alpha=alpha, cap=cap)
    assert experiments.main(["report", "--runs", str(root), "--out", str(out)]) == 0
    main = (out / "README.md").read_text().split("APPO over the cost form and alpha")[0]
    assert f"APPO ({form}, alpha {alpha:g}, clip {cap:g}) | 1 |" in main
    assert f"alpha {alpha * 7:g}," not in main


def test_prob_runs_at_any_clip_of_at_least_one_are_one_variant():
    # b <= 1, so a clip of 10 changes nothing: the report must not split them.
    s = {"maze": "default", "shaping": "vae", "cost_form": "prob", "alpha": 0.1}
    assert experiments.variant({**s, "max_cost": 10.0}) == experiments.variant(
        {**s, "max_cost": 1.0})
    odds = {**s, "cost_form": "odds"}
    assert experiments.variant({**odds, "max_cost": 10.0}) != experiments.variant(
        {**odds, "max_cost": 1.0})


def test_report_over_a_resumed_run_has_no_duplicate_steps_and_survives_a_torn_line(tmp_path):
    """A killed run logged steps 100 and 200 after its last checkpoint (100); the resumed
    run logged them again; a second kill tore the last line. The report reads it through
    RunDir.history(): each step once, the resumed values, no crash."""
    root, out = tmp_path / "grid", tmp_path / "out"
    d = _fake_run(root, "tiny", "none", 0, 1.0, 0.0, 10)
    with open(os.path.join(d, "metrics.jsonl"), "a") as f:
        f.write(json.dumps({"step": 100, "wall_s": 5.0, tb.EVAL_SUCCESS: 0.25}) + "\n")
        f.write(json.dumps({"step": 200, "wall_s": 9.0, tb.EVAL_SUCCESS: 0.75}) + "\n")
        f.write('{"step": 300, "wall_s": 12.0, "eval/succ')  # torn by a kill
    assert experiments.main(["report", "--runs", str(root), "--out", str(out)]) == 0
    rows = [json.loads(line) for line in
            (out / "runs" / "tiny-none-s0" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [0, 100, 200]
    assert rows[1][tb.EVAL_SUCCESS] == 0.25 and rows[2][tb.EVAL_SUCCESS] == 0.75


def test_suite_stands_for_every_suite_maze(tmp_path, capsys):
    from envs.maze import SUITE

    for m in SUITE:
        _fake_run(tmp_path, m, "none", 0, 1.0, 0.0, 10)
    rc = experiments.main(["run", "--out", str(tmp_path), "--mazes", "suite", "--shaping",
                           "none", "--seeds", "0"])
    assert rc == 0
    out = capsys.readouterr().out
    assert all(f"{m}-none-s0: done, skipped" in out for m in SUITE)


def test_the_committed_paper_report_is_what_report_makes_of_the_committed_runs(tmp_path):
    """results/paper/README.md is `python -m brax_safe.tools.experiments report` of the runs
    committed in results/paper/runs (made again here into another folder)."""
    root = os.path.join(os.path.dirname(__file__), "..", "results", "paper")
    rc = experiments.main(["report", "--runs", os.path.join(root, "runs"),
                           "--out", str(tmp_path), "--notes", os.path.join(root, "NOTES.md")])
    assert rc == 0
    with open(os.path.join(root, "README.md")) as f:
        committed = f.read()
    assert (tmp_path / "README.md").read_text() == committed
    assert "Interquartile means over seeds" in committed and "OmniSafe" in committed
