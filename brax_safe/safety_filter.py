"""The safety filter: acts before the env steps, from the belief along a predicted path.

Shielding in the sense of Alshiekh et al. (2018): the filter is part of the
environment the policy acts in. PPO trains on its own proposal; where the
proposal is predicted to lead into a location the belief b(l) of Eq. (4)
marks unsafe, the env executes a safe fallback instead.

The test of a proposal ``a`` is "can the robot still stop safely after
taking it?": a closed-form model of the Point robot (:class:`PointModel`)
takes ``a`` for one step and then brakes for ``horizon - 1`` steps (long
enough to stop from top speed), and the belief is read at every predicted
location. If its maximum passes ``threshold``, the fallback is the braking
candidate (brake, brake turning left, brake turning right) whose own
predicted path has the lowest maximum belief.

The belief is read from a :class:`BeliefMap`, the shield's belief evaluated
once on a 5 cm grid and looked up bilinearly in the jitted step, so checking
``4 x horizon`` locations per env costs a few gathers, not a VAE call each.
``oracle`` maps the ground truth (1 inside a hole, else 0) the same way.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import State, Wrapper

from envs.geodesic import DistanceField
from envs.point_maze import TurnServo


@dataclasses.dataclass(frozen=True)
class PointModel:
    """The planar dynamics of Safety Gym's Point robot, in closed form.

    Slides x, y with a motor along the heading; a hinge z with a velocity
    servo, integrated exactly as the env does (``envs.point_maze.TurnServo``,
    with its reaction on the slides). No floor friction (the robot has no z
    joint, so the floor carries no load): only joint damping slows a
    sideways drift. Semi-implicit Euler with ``substeps`` per 0.02 s step;
    wall contacts are ignored (a path through a wall is predicted to go on,
    the conservative side). Read from the env's MuJoCo model by
    :meth:`from_mj_model`.
    """

    mass: float
    damping_slide: float
    motor_gear: float
    motor_limit: float
    servo: TurnServo
    dt: float = 0.02
    substeps: int = 4

    @classmethod
    def from_mj_model(cls, m) -> PointModel:
        import mujoco

        body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "agent")
        jx = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "x")
        ax = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, "x")
        return cls(
            mass=float(m.body_subtreemass[body]),
            damping_slide=float(m.dof_damping[m.jnt_dofadr[jx]]),
            motor_gear=float(m.actuator_gear[ax, 0]),
            motor_limit=float(m.actuator_forcerange[ax, 1]),
            servo=TurnServo.from_mj_model(m),
        )

    def step(self, qpos: jax.Array, qvel: jax.Array, action: jax.Array):
        """One 0.02 s step: ``(qpos [3], qvel [3], action [2]) -> (qpos, qvel)``."""
        h = self.dt / self.substeps
        a = jnp.clip(action, -1.0, 1.0)

        def sub(carry, _):
            q, v = carry
            v = self.servo.apply(q, v, a[1], h)
            heading = jnp.stack([jnp.cos(q[2]), jnp.sin(q[2])])
            thrust = self.motor_gear * jnp.clip(a[0], -self.motor_limit, self.motor_limit)
            acc_xy = (thrust * heading - self.damping_slide * v[:2]) / self.mass
            v = jnp.concatenate([v[:2] + h * acc_xy, v[2:]])
            q = q + h * v
            return (q, v), None

        (qpos, qvel), _ = jax.lax.scan(sub, (qpos, qvel), None, self.substeps)
        return qpos, qvel

    def brake(self, qpos: jax.Array, qvel: jax.Array, turn: float = 0.0) -> jax.Array:
        """Full thrust against the velocity along the heading, and a turn command."""
        heading = jnp.stack([jnp.cos(qpos[2]), jnp.sin(qpos[2])])
        along = jnp.dot(heading, qvel[:2])
        return jnp.stack([-jnp.sign(along), jnp.asarray(turn, jnp.float32)])

    def predict(self, qpos: jax.Array, qvel: jax.Array, first: jax.Array, horizon: int,
                turn: float = 0.0) -> jax.Array:
        """Locations [horizon, 2]: ``first`` for one step, then braking (with ``turn``)."""
        q, v = self.step(qpos, qvel, first)

        def body(carry, _):
            q, v = carry
            q, v = self.step(q, v, self.brake(q, v, turn))
            return (q, v), q[:2]

        _, path = jax.lax.scan(body, (q, v), None, horizon - 1)
        return jnp.concatenate([q[None, :2], path])


@dataclasses.dataclass(frozen=True, eq=False)
class BeliefMap:
    """b(l) on a grid over the maze, looked up bilinearly (jittable)."""

    grid: DistanceField  # the same grid and lookup as the distance field; values = belief

    def __call__(self, xy):
        return self.grid.lookup(xy)

    @classmethod
    def from_belief(cls, maze, belief_fn, resolution: float = 0.05) -> BeliefMap:
        """Evaluates ``belief_fn(xy [N, 2]) -> [N]`` once on the grid. Host-side."""
        per = int(round(maze.cell_size / resolution))
        h, w = maze.nrows * per + 1, maze.ncols * per + 1
        x0, y0 = -maze.ncols * maze.cell_size / 2.0, maze.nrows * maze.cell_size / 2.0
        rows, cols = np.mgrid[0:h, 0:w]
        xy = np.stack([x0 + cols * resolution, y0 - rows * resolution], -1).reshape(-1, 2)
        values = np.asarray(jax.jit(belief_fn)(jnp.asarray(xy, jnp.float32))).reshape(h, w)
        grid = DistanceField(values=values.astype(np.float32), x0=float(x0), y0=float(y0),
                             resolution=float(resolution), free=np.ones((h, w), bool))
        return cls(grid)

    @classmethod
    def oracle(cls, maze, resolution: float = 0.05) -> BeliefMap:
        """The ground truth as a belief: 1 inside a hole, 0 elsewhere."""
        return cls.from_belief(maze, lambda xy: maze.in_hole(xy).astype(jnp.float32),
                               resolution)

    @classmethod
    def from_shield(cls, shield, resolution: float = 0.05) -> BeliefMap:
        """The shield's posterior-mean belief, Eqs. (4) and (8)."""
        from brax_safe import shield as sh

        fn = sh.belief_fn(shield, num_samples=1)
        return cls.from_belief(shield.maze, lambda xy: fn(shield.params, xy, None), resolution)


#: Fallback turn commands: brake straight, brake turning left, brake turning right.
FALLBACK_TURNS = (0.0, 1.0, -1.0)


def filter_action(model: PointModel, belief: BeliefMap, qpos: jax.Array, qvel: jax.Array,
                  proposal: jax.Array, threshold: float, horizon: int):
    """One env's filtered action (unbatched; vmap it).

    Returns:
      ``(action [2], intervened [], risk [])``: the proposal where its
      predicted path stays under ``threshold``, else the fallback with the
      lowest predicted belief; ``risk`` is the proposal's maximum belief.
    """
    risk = jnp.max(belief(model.predict(qpos, qvel, proposal, horizon)))
    fallbacks = []
    for turn in FALLBACK_TURNS:
        first = model.brake(qpos, qvel, turn)
        fallbacks.append((first, jnp.max(belief(model.predict(qpos, qvel, first, horizon,
                                                               turn)))))
    acts = jnp.stack([a for a, _ in fallbacks])
    risks = jnp.stack([r for _, r in fallbacks])
    intervened = risk > threshold
    action = jnp.where(intervened, acts[jnp.argmin(risks)], proposal)
    return action, intervened.astype(jnp.float32), risk


class SafetyFilterWrapper(Wrapper):
    """Replaces unsafe proposals before the env steps (batched: outside the vmap).

    ``metrics["filter_intervened"]`` is 1 on a step whose action was replaced
    (``training/filter_rate`` and ``eval/filter_rate`` average it);
    ``intervention_penalty`` is subtracted from that step's reward, so the
    policy can learn not to need the filter.
    """

    def __init__(self, env, model: PointModel, belief: BeliefMap, threshold: float,
                 horizon: int, intervention_penalty: float = 0.0):
        super().__init__(env)
        self._model, self._belief = model, belief
        self._threshold, self._horizon = float(threshold), int(horizon)
        self._penalty = float(intervention_penalty)

    def reset(self, rng: jax.Array) -> State:
        state = self.env.reset(rng)
        state.metrics["filter_intervened"] = jnp.zeros_like(state.reward)
        return state

    def filter(self, state: State, action: jax.Array):
        """``(action, intervened)`` for a batch of states and proposals."""
        ps = state.pipeline_state
        act, hit, _ = jax.vmap(filter_action, in_axes=(None, None, 0, 0, 0, None, None))(
            self._model, self._belief, ps.qpos, ps.qvel, action, self._threshold, self._horizon)
        return act, hit

    def step(self, state: State, action: jax.Array) -> State:
        act, hit = self.filter(state, action)
        nstate = self.env.step(state, act)
        nstate.metrics["filter_intervened"] = hit
        return nstate.replace(reward=nstate.reward - self._penalty * hit)
