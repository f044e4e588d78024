"""PPO-Lagrangian from the CLI as a user runs it: the env's cost through the oracle filter.

A file of its own, not test_cli_run's: it needs no shield and none of run1's programs, so
pytest-xdist runs it on the other worker beside run1's chain (conftest.SHARED_RUNS).
"""

import json
import os

import pytest
from conftest import ITER, TINY, cli

from brax_safe import lagrangian, runs
from brax_safe import tensorboard as tb


def test_ppo_lagrangian_through_the_oracle_filter_enters_no_hole(tmp_path):
    """--shaping cost --cost_limit 0.1 (PPO-Lagrangian) through the oracle safety filter.
    One run for four features, which would each pay their own compilation:
    - no hole is entered while training or in eval (the filter reads the truth), and the
      summary names the filter and counts its interventions as whole numbers;
    - alpha and the PID state are in metrics.jsonl, TensorBoard's row and each checkpoint's
      brax_safe.json (a resume goes on from them: test_run_faults' killed run, which has
      run1's --cost_limit);
    - the filter's rates are in the summary and in metrics.jsonl;
    - --learning_rate_schedule none keeps Adam's rate at --learning_rate.
    The VAE filter, the default under APPO's shaping, is in run1's."""
    run = tmp_path / "lag"
    out = cli([*TINY, "--shaping", "cost", "--cost_limit", "0.1", "--lagrangian_ki", "0.5",
               "--safety_filter", "oracle", "--learning_rate_schedule", "none",
               "--num_timesteps", str(2 * ITER), "--num_evals", "3", "--no-figures",
               "--run_dir", str(run)])
    assert out.returncode == 0, out.stderr[-3000:]
    assert "PPO/cost-Lagrangian (d = 0.1) + oracle filter" in out.stdout
    summary = json.loads((run / "summary.json").read_text())
    assert summary["shaping"] == "cost" and summary["safety_filter"] == "oracle"
    lag = summary["lagrange"]
    # One update per finished episode batch: 128 steps per env, one 100-step episode each.
    assert lag["cost_limit"] == 0.1 and lag["alpha"] >= 0.0 and lag["updates"] == 1
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["charts/alpha"] == pytest.approx(lag["alpha"])
    assert rows[-1]["charts/cost_error"] == pytest.approx(lag["error"])
    assert 0.0 <= summary["eval"]["filter_rate"] <= 1.0
    assert 0.0 <= summary["training"]["filter_rate"] <= 1.0
    assert rows[-1]["eval/filter_rate"] is not None
    assert rows[-1]["training/filter_rate"] is not None
    # No schedule: Adam's rate stays --learning_rate.
    assert [r[tb.LEARNING_RATE] for r in rows[1:]] == pytest.approx([3e-4] * (len(rows) - 1))
    acc = summary["accounting"]
    assert acc["training_hole_entries"] == 0 and summary["eval"]["hole_entries_per_episode"] == 0
    f = acc["safety_filter"]
    assert f["filter"] == "oracle" and isinstance(f["training_interventions"], int)
    assert f["training_hole_entries_with_filter"] == 0
    assert isinstance(summary["training"]["hole_entries_total"], int)
    assert acc["exploration_unsafe_records"] == 0  # no shield: nothing explored
    folder = runs.RunDir(str(run))
    _, ckpt = folder.latest_checkpoint()
    meta = runs.read_json(os.path.join(ckpt, runs.CHECKPOINT_META))
    assert meta["lagrange"] == pytest.approx({k: lag[k] for k in lagrangian.STATE})
