"""--cost_limit: the PID Lagrange multiplier's update, its wrapper in the rollout, and its
state through checkpoints and --resume. The CLI runs with it are test_cli_run's (APPO with a
cost limit, and PPO-Lagrangian through the VAE filter, which reuses that run's shield)."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Env, State
from brax.envs.wrappers import training as brax_training

from brax_safe import appo, episode_sums, lagrangian
from brax_safe.config import DEFAULTS


def _run(pid, costs, alpha=0.5):
    s = {k: jnp.asarray(v) for k, v in pid.init(alpha).items()}
    out = []
    for c in costs:
        s = pid.update(s, jnp.asarray(c, jnp.float32))
        out.append({k: float(v) for k, v in s.items()})
    return out


def test_a_cost_above_the_limit_raises_alpha_and_none_lowers_it_to_zero_not_below():
    pid = lagrangian.PIDLagrangian(cost_limit=0.1, kp=0.1, ki=0.05, kd=0.01, ema=0.5)
    up = _run(pid, [1.0] * 20)
    assert all(b["alpha"] > a["alpha"] for a, b in zip(up, up[1:], strict=False))
    down = _run(pid, [0.0] * 200)
    assert down[-1]["alpha"] == 0.0 and min(r["alpha"] for r in down) >= 0.0
    assert min(r["integral"] for r in down) >= 0.0


def test_plain_dual_ascent_is_the_kp_0_kd_0_case():
    pid = lagrangian.PIDLagrangian(cost_limit=0.2, kp=0.0, ki=0.1, kd=0.0)
    costs = [1.0, 0.5, 0.0, 0.3]
    alpha, expect = 0.5, []
    for c in costs:
        alpha = max(0.0, alpha + 0.1 * (c - 0.2))
        expect.append(alpha)
    got = [r["alpha"] for r in _run(pid, costs)]
    np.testing.assert_allclose(got, expect, rtol=1e-6)


def test_the_p_and_d_terms_act_on_the_smoothed_cost_and_its_rise():
    # P only: alpha = kp (J_ema - d) once the integral is spent (ki = 0, alpha0 = 0).
    pid = lagrangian.PIDLagrangian(cost_limit=0.1, kp=2.0, ki=0.0, kd=0.0, ema=0.5)
    r = _run(pid, [1.0, 0.0], alpha=0.0)
    assert r[0]["cost_ema"] == pytest.approx(1.0) and r[0]["alpha"] == pytest.approx(1.8)
    assert r[1]["cost_ema"] == pytest.approx(0.5) and r[1]["alpha"] == pytest.approx(0.8)
    # D only: a rising smoothed cost pushes, a falling one does not pull.
    pid = lagrangian.PIDLagrangian(cost_limit=0.1, kp=0.0, ki=0.0, kd=1.0, ema=0.5)
    r = _run(pid, [0.0, 1.0, 1.0, 0.0], alpha=0.0)
    assert r[0]["alpha"] == 0.0
    assert r[1]["alpha"] == pytest.approx(0.5)  # J_ema 0 -> 0.5
    assert r[2]["alpha"] == pytest.approx(0.25)  # 0.5 -> 0.75
    assert r[3]["alpha"] == 0.0  # falling


class Episodes(Env):
    """A batched-by-vmap toy env: each episode lasts 4 steps and enters ``cost`` holes."""

    def __init__(self, cost: float):
        self.cost = cost

    def reset(self, rng):
        z = jnp.zeros(())
        return State(pipeline_state=None, obs=jnp.zeros(1), reward=z, done=z,
                     metrics={"hole_entries": z}, info={"t": jnp.zeros((), jnp.int32)})

    def step(self, state, action):
        t = state.info["t"] + 1
        done = (t % 4 == 0).astype(jnp.float32)
        state.info["t"] = t
        return state.replace(done=done, metrics={"hole_entries": jnp.asarray(self.cost / 4)})

    @property
    def observation_size(self):
        return 1

    @property
    def action_size(self):
        return 1

    @property
    def backend(self):
        return "none"


def test_the_wrapper_updates_once_per_iteration_and_hands_its_state_out_at_epoch_ends():
    pid = lagrangian.PIDLagrangian(cost_limit=0.5, kp=0.1, ki=0.2, kd=0.1, ema=0.9)
    inner = brax_training.EpisodeWrapper(brax_training.VmapWrapper(Episodes(2.0)), 1000, 1)
    env = lagrangian.LagrangeWrapper(inner, pid, pid.init(0.3), iteration_steps=8,
                                     epoch_steps=16)
    state = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(0), 3))
    step = jax.jit(env.step)
    emitted = []
    for _ in range(32):
        state = step(state, jnp.zeros((3, 1)))
        emitted.append(np.asarray(state.info["episode_metrics"]["step_lagrange_alpha"]))
    # 4 updates (every 8 steps) from a cost of 2 per episode, as the host computes them.
    expect = _run(pid, [2.0] * 4, alpha=0.3)
    lag = state.info["lagrange"]
    for k in lagrangian.STATE:
        np.testing.assert_allclose(np.asarray(lag[k]), expect[-1][k], rtol=1e-5)
    assert np.asarray(state.info["shaping_alpha"]) == pytest.approx(expect[-1]["alpha"])
    # Only env 0 emits, only at epoch ends (steps 16 and 32): the epoch's sum is the state.
    emitted = np.stack(emitted)
    assert np.count_nonzero(emitted) == 2 and np.all(emitted[:, 1:] == 0)
    assert emitted[15, 0] == pytest.approx(expect[1]["alpha"])
    assert emitted[31, 0] == pytest.approx(expect[3]["alpha"])
    sums = episode_sums.epoch_sums({f"training/lagrange_{k}_steps": 0.5 for k in
                                    lagrangian.STATE}, scale=2)
    assert lagrangian.from_epoch_sums(sums)["alpha"] == 1.0


def test_a_resumed_run_starts_from_the_checkpoint_state():
    meta = appo.TrainingTotals(hole_entries=3).as_meta()
    state = {"alpha": 0.731, "integral": 0.7, "cost_ema": 0.42, "error": 0.32, "updates": 9.0}
    meta["lagrange"] = state
    totals = appo.TrainingTotals.from_meta(json.loads(json.dumps(meta)))
    cfg = DEFAULTS.replace(shaping="cost", cost_limit=0.1)
    pid, start = lagrangian.from_config(cfg.shaping, totals.lagrange)
    assert start == state and pid.cost_limit == 0.1
    _, fresh = lagrangian.from_config(cfg.shaping, appo.TrainingTotals().lagrange)
    assert fresh["alpha"] == cfg.shaping.alpha == fresh["integral"]
    assert lagrangian.from_config(DEFAULTS.shaping, totals.lagrange) is None
