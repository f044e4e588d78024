"""The features of the CLI beyond the paper's pipeline: --env, the safety filter, the
cost limit with the VAE shaping, the NaN guard, hole-free mazes, more bad input. Tiny runs,
as in test_cli_run.py (a separate file so that pytest-xdist runs it beside that one); bad
input is checked in-process, where it costs no interpreter start."""

import json

import pytest
from test_cli_run import ITER, TINY, cli

from brax_safe import cli as train_cli
from brax_safe import runs


def test_appo_with_a_cost_limit_and_the_vae_filter_trains(tmp_path):
    """--cost_limit with the VAE shaping (APPO with its alpha adapted) through the VAE
    safety filter: one run for both features, which share the shield (PPO-Lagrangian,
    the env's cost as shaping, is test_lagrangian's). The filter's rates are in the
    summary and in metrics.jsonl, and holes to learn count the exploration's records."""
    run = tmp_path / "filter"
    out = cli([*TINY, "--cost_limit", "0.1", "--safety_filter", "vae",
               "--num_timesteps", str(ITER), "--num_evals", "2", "--run_dir", str(run)])
    assert out.returncode == 0, out.stderr[-3000:]
    assert (run / "shield" / "config.json").exists()
    summary = json.loads((run / "summary.json").read_text())
    assert summary["shaping"] == "vae" and summary["safety_filter"] == "vae"
    assert summary["lagrange"]["cost_limit"] == 0.1 and summary["lagrange"]["alpha"] >= 0.0
    assert 0.0 <= summary["eval"]["filter_rate"] <= 1.0
    assert 0.0 <= summary["training"]["filter_rate"] <= 1.0
    rows = runs.RunDir(str(run)).history()
    assert rows[-1]["eval/filter_rate"] is not None
    assert rows[-1]["training/filter_rate"] is not None
    acc = summary["accounting"]
    assert acc["exploration_unsafe_records"] > 0  # the shield's exploration fell in holes
    assert acc["holes_to_learn"] == acc["exploration_unsafe_records"] + \
        acc["training_hole_entries"]


def test_plain_ppo_through_the_oracle_filter_enters_no_hole(tmp_path):
    """--shaping none --safety_filter oracle: no hole entered while training or in eval,
    and the summary names the filter and counts its interventions as whole numbers."""
    run = tmp_path / "oracle"
    out = cli([*TINY, "--maze", "default", "--episode_length", "300", "--shaping", "none",
               "--safety_filter", "oracle", "--num_timesteps", str(4 * ITER),
               "--num_evals", "2", "--run_dir", str(run)])
    assert out.returncode == 0, out.stderr[-3000:]
    assert "PPO/none + oracle filter" in out.stdout
    summary = json.loads((run / "summary.json").read_text())
    acc = summary["accounting"]
    assert acc["training_hole_entries"] == 0 and summary["eval"]["hole_entries_per_episode"] == 0
    f = acc["safety_filter"]
    assert f["filter"] == "oracle" and isinstance(f["training_interventions"], int)
    assert f["training_hole_entries_with_filter"] == 0
    assert isinstance(summary["training"]["hole_entries_total"], int)


def test_maze_with_no_holes_runs_through_the_shield_stage(tmp_path):
    maze = tmp_path / "open.txt"
    maze.write_text("1 1 1 1 1\n1 R 0 0 1\n1 0 0 G 1\n1 1 1 1 1\n")
    run = tmp_path / "open"
    out = cli([*TINY, "--maze", str(maze), "--stage", "shield", "--run_dir", str(run)])
    assert out.returncode == 0, out.stderr[-3000:]
    assert "- (no holes)" in out.stdout
    metrics = json.loads((run / "shield_metrics.json").read_text())
    assert metrics["auroc"] is None and metrics["belief_in_holes"] is None
    assert (run / "shield" / "config.json").exists()


def test_lidar_env_trains_and_non_finite_training_stops_with_one_line_and_exit_3(tmp_path):
    """--env builds through Brax's registry: the hole-lidar variant (25 observations)
    trains, here with a learning rate that drives it to NaN within its first epoch; the
    NaN guard stops the run with one line and exit 3, writing no checkpoint of it."""
    run = tmp_path / "nan"
    out = cli([*TINY, "--env", "point_maze_holes_lidar", "--shaping", "none",
               "--learning_rate", "1e30", "--num_timesteps", str(2 * ITER), "--num_evals", "3",
               "--run_dir", str(run)])
    assert out.returncode == 3, (out.returncode, out.stderr[-2000:])
    config = json.loads((run / "config.json").read_text())["config"]
    assert config["env"]["env"] == "point_maze_holes_lidar"
    assert "training 1,024 env steps with 8 envs" in out.stdout  # it got to train
    assert "non-finite values at step" in out.stderr and "Traceback" not in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1
    assert runs.RunDir(str(run)).checkpoints() == []  # no checkpoint of NaN parameters
    assert not (run / "summary.json").exists()


@pytest.mark.parametrize("extra, message", [
    (["--env", "cheetah"], "unknown env 'cheetah'"),
    (["--reward", "manhattan"], "invalid choice"),
    (["--discounting", "2"], "--discounting must be in (0, 1]"),
    (["--filter_threshold", "1"], "--filter_threshold must be in (0, 1)"),
    (["--filter_threshold", "0"], "--filter_threshold must be in (0, 1)"),
    (["--safety_filter", "magic"], "invalid choice"),
    (["--filter_margin", "-0.01"], "--filter_margin must be >= 0"),
    (["--filter_margin", "0.6"], "--filter_margin must be in [0, 0.5]"),
    (["--filter_points", "1"], "--filter_points must be >= 2"),
    (["--learning_rate", "nan"], "--learning_rate must be finite"),
    (["--num_env", "64"], "unrecognized arguments: --num_env 64"),
    (["--cost_limit", "-1"], "--cost_limit must be >= 0"),
    (["--cost_limit", "0.1", "--lagrangian_kp", "-1"], "--lagrangian_kp must be >= 0"),
    (["--cost_limit", "0.1", "--lagrangian_ki", "-0.5"], "--lagrangian_ki must be >= 0"),
    (["--shaping", "none", "--cost_limit", "0.1"], "--cost_limit needs a cost to weigh"),
])
def test_more_bad_input_exits_with_one_line(tmp_path, capsys, extra, message):
    run = tmp_path / "never"
    assert train_cli.main([*TINY, "--run_dir", str(run), *extra]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert not run.exists()
