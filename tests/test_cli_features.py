"""The features of the CLI beyond the paper's pipeline: --env, the NaN stop, a failing write,
more bad input; all in-process, where they cost no interpreter start or compilation (a
hole-free maze of the user's goes through test_shield's shield stage; the cost limit with
the VAE shaping is test_cli_run's first run, with the env's cost through the oracle filter
test_cli_lagrangian's)."""

import json

import pytest
from conftest import TINY

from brax_safe import cli as train_cli
from brax_safe import pipeline
from brax_safe.config import DEFAULTS
from envs.maze import load_maze


def test_env_flag_builds_the_lidar_variant_through_brax_s_registry():
    """--env builds through Brax's registry: the hole-lidar variant, with its 25
    observations, and the run's settings reach it."""
    cfg, env = pipeline.prepare(DEFAULTS.replace(env="point_maze_holes_lidar", maze="tiny",
                                                 episode_length=100), "cpu")
    assert env.observation_size == 25  # 9 + the 16 lidar bins
    assert env.maze.source == load_maze("tiny").source
    assert env.episode_length == cfg.ppo.episode_length == 100


def test_non_finite_training_stops_with_one_line_and_exit_3(tmp_path, capsys, monkeypatch):
    """A non-finite loss, parameter or eval metric (appo.CheckpointGuard raises it, as
    test_appo's NaN test shows, before writing that checkpoint) ends the CLI with one
    line and exit 3, and the run folder keeps what it had."""
    def diverge(*args, **kwargs):
        raise pipeline.NonFiniteError("non-finite values at step 512 (losses/total_loss); "
                                      "the last good checkpoint is the resume point")

    monkeypatch.setattr(pipeline, "train_stage", diverge)
    run = tmp_path / "nan"
    assert train_cli.main([*TINY, "--shaping", "none", "--run_dir", str(run)]) == 3
    err = capsys.readouterr().err
    assert "non-finite values at step" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1, err
    assert (run / "config.json").exists() and not (run / "summary.json").exists()


@pytest.mark.parametrize("fault", [
    "checkpoint 1,024 could not be written (No space left on device)", "disk"])
def test_a_failing_write_stops_with_one_line_and_exit_4(tmp_path, capsys, monkeypatch,
                                                         fault):
    """A write that fails while training (a full disk: appo.CheckpointGuard's RunWriteError,
    as test_appo shows, or a plain OSError from another write) ends the CLI with one line
    and exit 4 that says the complete checkpoints are the resume point."""
    import errno

    from brax_safe import runs

    def full(*args, **kwargs):
        if fault == "disk":
            raise OSError(errno.ENOSPC, "No space left on device")
        raise runs.RunWriteError(fault)

    monkeypatch.setattr(pipeline, "train_stage", full)
    assert train_cli.main([*TINY, "--shaping", "none", "--run_dir", str(tmp_path / "r")]) == 4
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert err.startswith("train.py: error:") and "No space left on device" in err, err
    assert "--resume continues from the newest" in err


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
    (["--shield", "online", "--shield_refit_every", "0"], "--shield_refit_every must be >= 1"),
    (["--shield_refit_idle_steps", "0"], "--shield_refit_idle_steps must be >= 1"),
    (["--shield", "online", "--shield_reservoir", "100"],
     "--shield_reservoir 100 is smaller than one batch (--shield_refit_batch 256)"),
    (["--shield", "pretrained", "--explore_samples", "0"], "--explore_samples 0 leaves D empty"),
    (["--shield", "online", "--belief_samples", "4"], "--belief_samples must be 0"),
    (["--maze", "defualt"], "unknown maze 'defualt': did you mean 'default'?"),
    (["--eval_only", "--resume"], "--eval_only evaluates a run as it stands and --resume"),
    (["--stage", "shield", "--explore_samples", "0"], "gives the VAE no data to fit"),
    (["--stage", "shield", "--shaping", "none", "--safety_filter", "none"],
     "this run uses no shield"),
])
def test_more_bad_input_exits_with_one_line(tmp_path, capsys, extra, message):
    run = tmp_path / "never"
    assert train_cli.main([*TINY, "--run_dir", str(run), *extra]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert not run.exists()


def test_a_run_folder_that_is_a_file_is_refused_and_left_as_it_was(tmp_path, capsys):
    path = tmp_path / "notes.md"
    path.write_text("mine")
    assert train_cli.main([*TINY, "--run_dir", str(path)]) == 2
    err = capsys.readouterr().err
    assert "is a file, not a run folder" in err and len(err.strip().splitlines()) == 1, err
    assert path.read_text() == "mine"


def test_num_timesteps_is_rounded_to_whole_epochs_with_one_line_and_config_json_says_so(
        tmp_path, capsys):
    """--num_timesteps 20480 at 4 evals of 512-step iterations: Brax runs 3 epochs of whole
    iterations, 14 of them each (21,504 steps), and config.json holds what runs. (A
    --stage shield run: the config is written before any stage, and nothing is trained.)"""
    run = tmp_path / "r"
    args = [*TINY, "--num_timesteps", "20480", "--num_evals", "4", "--stage", "shield",
            "--explore_samples", "2000", "--shield_steps", "10", "--run_dir", str(run)]
    assert train_cli.main(args) == 0
    notes = [line for line in capsys.readouterr().err.splitlines() if "rounded up" in line]
    assert notes == ["train.py: note: --num_timesteps 20,480 is rounded up to 21,504: 3 "
                     "epochs of 14 PPO iteration(s) of 512 steps (batch_size x "
                     "num_minibatches x unroll_length)"], notes
    saved = json.loads((run / "config.json").read_text())
    assert saved["config"]["ppo"]["num_timesteps"] == saved["ppo_total_steps"] == 21_504


def test_config_file_starts_a_new_run_from_its_settings_and_flags_override_it(tmp_path,
                                                                           capsys):
    """--config FILE: a file of flag names, or a run's config.json (its sections), gives a
    new run's settings; flags given beside it win; its run_dir never carries over; a
    missing file or an unknown setting is one line and exit 2."""
    flat = tmp_path / "mine.json"
    flat.write_text(json.dumps({"maze": "tiny", "num_envs": 8, "seed": 3, "run_dir": "x"}))
    cfg, _ = train_cli._config(["--config", str(flat), "--seed", "5"])
    assert (cfg.env.maze, cfg.ppo.num_envs, cfg.run.seed, cfg.run.run_dir) == (
        "tiny", 8, 5, None)
    saved = tmp_path / "config.json"
    saved.write_text(json.dumps({"config": DEFAULTS.replace(maze="corridor", alpha=0.3)
                                 .to_json(), "command": "python train.py"}))
    cfg, _ = train_cli._config(["--config", str(saved)])
    assert cfg == DEFAULTS.replace(maze="corridor", alpha=0.3)
    for bad, message in (([str(tmp_path / "nope.json")], "No such file"),
                         ([str(flat), "--resume", "--run_dir", "r"], "--config starts a new run")):
        assert train_cli.main(["--config", *bad]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, err
    flat.write_text(json.dumps({"num_env": 8}))
    assert train_cli.main(["--config", str(flat)]) == 2
    err = capsys.readouterr().err
    assert "unknown setting 'num_env'" in err and len(err.strip().splitlines()) == 1, err
