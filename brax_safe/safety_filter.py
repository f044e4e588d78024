"""The safety filter: a proposal passes only if a backup can still bring the robot to rest safely.

A predictive safety filter (Wabersich and Zeilinger 2021) used as a shield (Alshiekh et al.
2018): the filter is part of the env the policy acts in, PPO trains on its own proposal,
and the env executes the proposal only where, after one step of it, the backup
(:meth:`PointModel.backup`) still stops the robot outside U = {l : b(l) > threshold}
(``vae``: the shield's belief of Eq. 4 near D's falls, joined with them; ``oracle``: the
hole discs). :class:`ClearanceField` holds a lower bound of the distance to U on a 5 cm
grid; :meth:`SafetyFilter.certified` checks the backup's straight stop path against it
(:meth:`PointModel.stop_path`), walls by their worst case (:meth:`SafetyFilter.next_clearance`).
A refused proposal becomes the proposal without thrust where that passes
(``--filter_fallback nearest``), else the backup. Why an accepted step leaves a safe
backup at the next one (recursive feasibility), the backup's phases and the measurements:
docs/method.md, "The safety filter".
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from brax.envs.base import State, Wrapper

from brax_safe.clearance import KEY, ClearanceField  # noqa: F401  (ClearanceField: re-export)
from brax_safe.config import DEFAULTS, ConfigError, FilterConfig
from envs import geodesic
from envs.point_maze import CONTROL_DT, TurnServo

#: The belief map's and the clearance field's grid spacing, metres: the project's one grid.
RESOLUTION = geodesic.RESOLUTION
#: The backup thrusts once the heading is this close to the velocity's line, rad.
ALIGN_TOL = 0.1
#: Closer to U than the clearance, a proposal must improve the stop path's clearance by
#: this much, m: above the model's one-step error away from walls (walls: the contact
#: rule), below the 0.3 mm that a step from rest away from U gains.
IMPROVE = 1e-4
#: Below this speed the robot counts as at rest, m/s.
REST_SPEED = 1e-3
#: A step in contact with a wall can raise the robot's speed by at most
#: ``CONTACT_KICK_SPIN |w| + CONTACT_KICK_SPEED |v|`` (the sphere's friction turns its spin
#: into a roll along the wall; the contact's push): the largest of 20,000 random steps
#: within 3 cm of a wall stayed 2 mm/s under it (``python -m brax_safe.tools.filter_audit``'s
#: ``contact_kick_excess``).
CONTACT_KICK_SPIN = 0.1
CONTACT_KICK_SPEED = 0.1
#: Slower than ``ALIGN_SPEED`` and turning slower than this (rad/s), a step in contact with
#: a wall moves the robot within 0.1 mm of the model's prediction: its contact bound is off.
SPIN_REST = 0.3
#: Below this speed the backup no longer turns (a spin makes the mass centre's velocity
#: uncertain by a few cm/s; the slides' damping alone stops it within 3 cm), m/s.
ALIGN_SPEED = 0.05
#: ``--filter_fallback nearest``: the scales of a refused proposal's thrust tried next, in
#: order, its turn command kept; the backup where none is certified. Only no thrust: on the
#: approach to a hole at 0-1 m/s, half the thrust passed nowhere that full thrust failed (a
#: step's thrust hardly moves the stop path), coasting did in the last 7-16 mm before
#: braking (``tests/test_safety_filter.py``); each candidate costs one more stop path.
NEAREST_THRUST = (0.0,)


class FilterError(ConfigError):
    """The env cannot be filtered: it lacks the robot model the filter reads (a bad
    setting: one line and exit 2)."""


@dataclasses.dataclass(frozen=True)
class PointModel:
    """The planar dynamics of Safety Gym's Point robot, in closed form.

    Slides x, y with a motor along the heading; a hinge z with a velocity
    servo, integrated exactly as the env does (``envs.point_maze.TurnServo``,
    with its reaction on the slides). No floor friction (the robot has no z
    joint, so the floor carries no load): only joint damping slows a
    sideways drift. Semi-implicit Euler with ``substeps`` per 0.02 s step,
    the env's own MJX substeps (2 at its default 10 ms timestep); wall
    contacts are ignored. Read from the env's MuJoCo model by
    :meth:`from_mj_model`.
    """

    mass: float
    damping_slide: float
    motor_gear: float
    motor_limit: float
    servo: TurnServo
    dt: float = CONTROL_DT
    substeps: int = 4

    @classmethod
    def from_mj_model(cls, m) -> PointModel:
        """Reads the robot from a MuJoCo model with body ``agent``, slides ``x``, ``y``,
        hinge ``z`` and actuators ``x``, ``z`` (``envs/assets/point.xml``).

        Raises:
          FilterError: the model lacks one of them.
        """
        import mujoco

        ids = {}
        for kind, obj, name in (("body", mujoco.mjtObj.mjOBJ_BODY, "agent"),
                                ("joint", mujoco.mjtObj.mjOBJ_JOINT, "x"),
                                ("joint", mujoco.mjtObj.mjOBJ_JOINT, "z"),
                                ("actuator", mujoco.mjtObj.mjOBJ_ACTUATOR, "x"),
                                ("actuator", mujoco.mjtObj.mjOBJ_ACTUATOR, "z")):
            i = mujoco.mj_name2id(m, obj, name)
            if i < 0:
                raise FilterError(f"the env's MuJoCo model has no {kind} named {name!r}, "
                                  "which the safety filter's Point model reads")
            ids[kind, name] = i
        return cls(
            mass=float(m.body_subtreemass[ids["body", "agent"]]),
            damping_slide=float(m.dof_damping[m.jnt_dofadr[ids["joint", "x"]]]),
            motor_gear=float(m.actuator_gear[ids["actuator", "x"], 0]),
            motor_limit=float(m.actuator_forcerange[ids["actuator", "x"], 1]),
            servo=TurnServo.from_mj_model(m),
            substeps=max(1, int(round(CONTROL_DT / float(m.opt.timestep)))),
        )

    # -- derived constants ------------------------------------------------------------

    @property
    def thrust(self) -> float:
        """The motor's full force, N."""
        return self.motor_gear * self.motor_limit

    @property
    def tau(self) -> float:
        """The slides' time constant m / c, s."""
        return self.mass / self.damping_slide

    @property
    def max_turn_rate(self) -> float:
        """The yaw rate at full turn command (servo force clamped against the damping)."""
        s = self.servo
        return s.gear * s.limit / s.damping

    @property
    def turn_rate_per_command(self) -> float:
        """The yaw rate per unit command where the servo is not clamped."""
        s = self.servo
        return s.gear * s.kv / (s.gear ** 2 * s.kv + s.damping)

    # -- dynamics ---------------------------------------------------------------------

    def step(self, qpos: jax.Array, qvel: jax.Array, action: jax.Array):
        """One 0.02 s step: ``(qpos [3], qvel [3], action [2]) -> (qpos, qvel)``."""
        h = self.dt / self.substeps
        a = jnp.clip(action, -1.0, 1.0)
        thrust = self.motor_gear * jnp.clip(a[0], -self.motor_limit, self.motor_limit)
        q, v = qpos, qvel
        for _ in range(self.substeps):  # unrolled: a few fused elementwise ops
            v = self.servo.apply(q, v, a[1], h)
            heading = jnp.stack([jnp.cos(q[2]), jnp.sin(q[2])])
            acc_xy = (thrust * heading - self.damping_slide * v[:2]) / self.mass
            v = jnp.concatenate([v[:2] + h * acc_xy, v[2:]])
            q = q + h * v
        return q, v

    # -- the mass centre ----------------------------------------------------------------
    # The mass centre sits ``offset`` ahead of the hinge (the pointer's mass), so a turn
    # swings the hinge, which is the robot's centre (qpos), round it: each change of the
    # yaw rate kicks the slides (TurnServo's reaction) while the mass centre's velocity
    # stays. The backup aligns with, and the stop path follows, the mass centre.

    @property
    def offset(self) -> float:
        """The mass centre's distance ahead of the hinge, m."""
        return float(math.hypot(*self.servo.lever))

    def _lever(self, yaw: jax.Array) -> jax.Array:
        lx, ly = self.servo.lever
        c, s = jnp.cos(yaw), jnp.sin(yaw)
        return jnp.stack([c * lx - s * ly, s * lx + c * ly])

    def centre_of_mass(self, qpos: jax.Array, qvel: jax.Array):
        """``(position [2], velocity [2])`` of the mass centre: the hinge's plus the lever's
        (the velocity the servo's reaction leaves unchanged)."""
        lever = self._lever(qpos[2])
        offset = jnp.stack([lever[1], -lever[0]])  # lever = z x offset
        return qpos[:2] + offset, qvel[:2] + lever * qvel[2]

    def misalignment(self, qpos: jax.Array, qvel: jax.Array) -> jax.Array:
        """The angle from the heading's axis to the mass centre's velocity, in [-pi/2, pi/2)."""
        _, v = self.centre_of_mass(qpos, qvel)
        phi = jnp.arctan2(v[1], v[0]) - qpos[2]
        return jnp.mod(phi + jnp.pi / 2, jnp.pi) - jnp.pi / 2

    def backup(self, qpos: jax.Array, qvel: jax.Array) -> jax.Array:
        """The backup controller's action [2]: align the thrust axis with the velocity,
        then thrust against it (docs/method.md, "The backup")."""
        _, v = self.centre_of_mass(qpos, qvel)
        moving = jnp.linalg.norm(v) > ALIGN_SPEED
        phi = jnp.where(moving, self.misalignment(qpos, qvel), 0.0)
        # The turn rate that closes phi in one step, as a command (the servo clamps it).
        turn = jnp.clip(phi / self.dt / self.turn_rate_per_command, -1.0, 1.0)
        heading = jnp.stack([jnp.cos(qpos[2]), jnp.sin(qpos[2])])
        along = jnp.dot(heading, v)
        # Full thrust against the velocity, or the force that stops it in one step.
        push = -along * self.mass / (self.motor_gear * self.dt)
        push = jnp.where(jnp.abs(phi) <= ALIGN_TOL, jnp.clip(push, -1.0, 1.0), 0.0)
        return jnp.stack([push, turn])

    def stop_path(self, qpos: jax.Array, qvel: jax.Array):
        """The backup's path to rest from ``(qpos, qvel)``, in closed form.

        Returns:
          ``(start [2], direction [2], length [], sideways [])``: the robot's
          centre stays within ``sideways`` metres of the segment from
          ``start`` (the centre itself) along the unit ``direction`` for
          ``length`` metres. The mass centre runs along the segment shifted by
          its offset; the centre differs from that shift only by the offset's
          turn, at most ``offset x`` the angle the backup still turns (what is
          left to align, or the spin the servo stops within a few ms), plus
          the push of a thrust up to ``ALIGN_TOL`` off the velocity.
        """
        _, v = self.centre_of_mass(qpos, qvel)
        start = qpos[:2]
        speed = jnp.linalg.norm(v)
        direction = v / jnp.maximum(speed, 1e-9)
        phi = jnp.abs(self.misalignment(qpos, qvel))
        tau, dt = self.tau, self.dt
        # Turning, no thrust: the speed decays with the slides' damping.
        t_turn = jnp.maximum(phi - ALIGN_TOL, 0.0) / self.max_turn_rate + dt
        turn_len = speed * tau * (1.0 - jnp.exp(-t_turn / tau))
        v1 = speed * jnp.exp(-t_turn / tau)
        # Braking at full force (reduced by the misalignment), plus one step of delay
        # before the first push and one for the last, proportional, one.
        force = self.thrust * math.cos(ALIGN_TOL)
        vt = force / self.damping_slide  # the speed at which damping equals the force
        brake_len = tau * (v1 - vt * jnp.log1p(v1 / vt)) + 2 * dt * v1
        aligning = speed > ALIGN_SPEED
        creep = speed * (tau + 2 * dt)  # no turn: the damping stops it, pushes only help
        length = jnp.where(aligning, turn_len + brake_len,
                           jnp.where(speed > REST_SPEED, creep, 0.0))
        turn = jnp.where(aligning, phi + 0.02, 0.0) + 0.01 * jnp.abs(qvel[2])
        swing = self.offset * jnp.minimum(turn, 2.0)
        push = brake_len * jnp.sin(jnp.minimum(phi, ALIGN_TOL))  # thrust off the velocity
        sideways = swing + jnp.where(aligning, push, 0.0)
        return start, direction, length, sideways

    def contact_bound(self, qvel: jax.Array, v1: jax.Array):
        """``(kick, reach)`` of one step from velocity ``qvel`` to the predicted ``v1`` if
        the sphere touches a wall: the most the contact can add to the speed
        (``CONTACT_KICK_*``) and the farthest the robot can then land from the predicted
        position, m."""
        speed = jnp.linalg.norm(qvel[..., :2], axis=-1)
        spin = jnp.maximum(jnp.abs(qvel[..., 2]), jnp.abs(v1[..., 2]))
        kick = CONTACT_KICK_SPIN * spin + CONTACT_KICK_SPEED * speed
        return kick, (speed + self.thrust / self.mass * self.dt + kick) * self.dt

    def worst_stop(self, speed: jax.Array) -> jax.Array:
        """The backup's longest path to rest from ``speed`` in any direction (a quarter
        turn first), m."""
        q = jnp.zeros(3)
        v = jnp.stack([jnp.zeros_like(speed), speed, jnp.zeros_like(speed)])
        _, _, length, sideways = self.stop_path(q, v)
        return length + sideways


@dataclasses.dataclass(frozen=True, eq=False)
class SafetyFilter:
    """The filter of one env: its robot model, its clearance field and its margin.

    ``wrap(env)`` puts it into a (batched) wrapper stack; ``filter(state,
    action)`` filters a batch outside one (the final evaluation).
    """

    model: PointModel
    field: ClearanceField
    margin: float = DEFAULTS.filter.filter_margin
    points: int = DEFAULTS.filter.filter_points
    intervention_penalty: float = DEFAULTS.filter.intervention_penalty
    #: ``--shield online``: its ``OnlineShield``; the field's values then come from the
    #: state the filter is given (``online_shield.KEY``), ``field`` keeps the grid's layout.
    online: object | None = None  # a brax_safe.online_shield.OnlineShield
    #: ``--filter_fallback``: what a refused proposal becomes: ``backup``, the backup
    #: controller's braking; ``nearest``, the first certified of :meth:`candidates`.
    fallback: str = DEFAULTS.filter.filter_fallback

    @property
    def clearance(self) -> float:
        """The distance to U every point of a certified path keeps: margin + lookup error."""
        return self.margin + self.field.lookup_error

    def path_clearance(self, qpos: jax.Array, qvel: jax.Array) -> jax.Array:
        """The least clearance to U along the backup's stop path from ``(qpos, qvel)``,
        less the path's sampling and sideways slack (one env; leading axes batch).

        Where the segment meets a wall, the robot bounces or slides and then
        aligns and brakes anew, so from the first contact on it is only known
        to stay within :meth:`PointModel.worst_stop` of the contact point: the
        clearance there counts less that radius.
        """
        return self._path(qpos, qvel)[0]

    def _path(self, qpos: jax.Array, qvel: jax.Array, corners=None):
        """``(path_clearance, clearance at the start, wall gap at the start, the path's
        clearance to the remembered falls alone)``."""
        if qpos.ndim > 1:
            return jax.vmap(lambda q, v: self._path(q, v, corners))(qpos, qvel)
        start, direction, length, sideways = self.model.stop_path(qpos, qvel)
        s = jnp.linspace(0.0, 1.0, self.points) * length
        pts = start + s[:, None] * direction
        d, gap, mem = self.field.clearances(pts, corners)
        wall = gap < self.field.lookup_error
        # Before the first contact, the clearance itself; from it on, the clearance at
        # the contact point less the longest stop (read as sums: one fused reduction).
        idx = jnp.arange(self.points)
        first = jnp.min(jnp.where(wall, idx, self.points))
        hit = first < self.points
        before = jnp.min(jnp.where(idx < first, d, jnp.inf))
        at_contact = jnp.sum(jnp.where(idx == first, d, 0.0))
        bounce = at_contact - self.model.worst_stop(jnp.linalg.norm(qvel[:2]))
        least = jnp.where(hit, jnp.minimum(before, bounce), before)
        # Between two samples the field (sqrt(2)-Lipschitz once interpolated) can dip
        # by at most this much.
        gap_sampling = math.sqrt(2.0) * 0.5 * length / (self.points - 1)
        slack = gap_sampling + sideways
        return least - slack, d[0], gap[0], jnp.min(mem) - slack

    def certified(self, qpos: jax.Array, qvel: jax.Array) -> jax.Array:
        """Is ``(qpos, qvel)`` in the filter's safe set: does the backup's path keep the
        clearance? (one env)"""
        return self.path_clearance(qpos, qvel) > self.clearance

    def next_clearance(self, qpos: jax.Array, qvel: jax.Array, proposal: jax.Array,
                       corners=None):
        """``(the next state's path clearance, the present one's)`` for one step of
        ``proposal`` (one env).

        The model has no walls. Where the sphere may touch one during the
        step, the next state is known only within the step's reach of the
        predicted one, at a speed raised by up to the contact's kick and in
        any direction (``CONTACT_KICK_*``), so its clearance is at most the
        predicted position's less that reach and the longest stop from that
        speed. A robot at rest and hardly turning is exempt: its contact
        moves it by less than the model's own error.
        """
        after, now, _ = self.next_clearances(qpos, qvel, proposal[None], corners)
        return after[0], now

    def next_clearances(self, qpos: jax.Array, qvel: jax.Array, proposals: jax.Array,
                        corners=None):
        """:meth:`next_clearance` of ``K`` proposals ``[K, 2]`` from one state:
        ``(after [K], now [], memory [K])``, every stop path in one batch of ``K + 1``;
        ``memory``: each next state's stop path's clearance to the remembered falls alone."""
        m = self.model
        q1, v1 = jax.vmap(lambda a: m.step(qpos, qvel, a))(proposals)
        least, d0, g0, mem = self._path(jnp.concatenate([q1, qpos[None]]),
                                        jnp.concatenate([v1, qvel[None]]), corners)
        after, now, d1, gap0 = least[:-1], least[-1], d0[:-1], g0[-1]
        kick, reach = m.contact_bound(qvel, v1)
        touching = gap0 < reach + self.field.lookup_error
        lively = ((jnp.linalg.norm(qvel[:2]) > ALIGN_SPEED)
                  | (jnp.maximum(jnp.abs(qvel[2]), jnp.abs(v1[:, 2])) > SPIN_REST))
        bound = d1 - reach - jax.vmap(m.worst_stop)(jnp.linalg.norm(v1[:, :2], axis=-1) + kick)
        after = jnp.where(touching & lively, jnp.minimum(after, bound), after)
        return after, now, mem[:-1]

    def candidates(self, proposal: jax.Array) -> jax.Array:
        """The actions tried in order, ``[K, 2]``: the proposal, then (``fallback
        nearest``) its thrust scaled by each of ``NEAREST_THRUST`` (no thrust) with its turn
        kept."""
        if self.fallback == "backup":
            return proposal[None]
        scales = jnp.asarray((1.0,) + NEAREST_THRUST)
        return jnp.stack([proposal[0] * scales, jnp.broadcast_to(proposal[1], scales.shape)],
                         axis=-1)

    def filter_one(self, qpos: jax.Array, qvel: jax.Array, proposal: jax.Array,
                   corners=None):
        """One env's ``(action [2], intervened [], at_memory [])``.

        A candidate (:meth:`candidates`) passes if the state it leads to is
        certified (or, where the present state is not, if its stop path
        improves on the present one's clearance by ``IMPROVE``). The first
        that passes is executed, the backup if none does; ``intervened`` is 1
        where the proposal itself did not pass, ``at_memory`` where, besides, the
        proposal's stop path came within the clearance of a remembered fall (a fall the
        memory keeps from happening again). Every executed candidate certified its own
        next state, so the recursive-feasibility argument (docs/method.md) holds for
        each of them as for the proposal.
        """
        cands = self.candidates(proposal)
        after, now, memory = self.next_clearances(qpos, qvel, cands, corners)
        ok = (after > self.clearance) | (after >= now + IMPROVE)
        first = jnp.argmax(ok)  # the first that passes (0 where none does: masked below)
        action = jnp.where(ok[first], cands[first], self.model.backup(qpos, qvel))
        refused = ~ok[0]
        return (action, refused.astype(jnp.float32),
                (refused & (memory[0] <= self.clearance)).astype(jnp.float32))

    def filter(self, state: State, action: jax.Array):
        """``(action, intervened, at_memory)`` for a batch of states and proposals
        (:meth:`filter_one`)."""
        ps = state.pipeline_state
        corners = None
        if self.online is not None and KEY in state.info:
            corners = self.online.corners(state.info[KEY])
        return jax.vmap(lambda q, v, a: self.filter_one(q, v, a, corners))(
            ps.qpos, ps.qvel, action)

    def wrap(self, env) -> SafetyFilterWrapper:
        return SafetyFilterWrapper(env, self)


#: The metrics :class:`SafetyFilterWrapper` adds to every step.
FILTER_METRICS = ("filter_intervened", "filter_memory", "filter_memory_onset")


def with_filter_metrics(state: State) -> State:
    """``state`` with the filter's metrics at zero (a reset's, or a stack built by hand)."""
    for name in FILTER_METRICS:
        state.metrics[name] = jnp.zeros_like(state.reward)
    return state


class SafetyFilterWrapper(Wrapper):
    """Replaces unsafe proposals before the env steps (batched: outside the vmap).

    ``metrics["filter_intervened"]`` is 1 on a step whose action was replaced
    (``training/filter_rate`` and ``eval/filter_rate`` average it),
    ``metrics["filter_memory"]`` where that proposal led at a remembered fall, and
    ``metrics["filter_memory_onset"]`` where it did so and the step before did not (an
    approach turned back, counted once however many steps the robot waits there);
    ``intervention_penalty`` is subtracted from that step's reward, so the
    policy can learn not to need the filter.
    """

    def __init__(self, env, safety: SafetyFilter):
        super().__init__(env)
        self.safety = safety

    def reset(self, rng: jax.Array) -> State:
        state = self.env.reset(rng)
        return with_filter_metrics(state)

    def filter(self, state: State, action: jax.Array):
        """``(action, intervened)`` for a batch (:meth:`SafetyFilter.filter`'s first two)."""
        return self.safety.filter(state, action)[:2]

    def step(self, state: State, action: jax.Array) -> State:
        act, hit, memory = self.safety.filter(state, action)
        nstate = self.env.step(state, act)
        nstate.metrics["filter_intervened"] = hit
        nstate.metrics["filter_memory"] = memory
        nstate.metrics["filter_memory_onset"] = memory * (1.0 - state.metrics["filter_memory"])
        return nstate.replace(reward=nstate.reward - self.safety.intervention_penalty * hit)


def build(env, kind: str, threshold: float, margin: float, points: int,
          intervention_penalty: float, fallback: str, shield=None,
          online=None, support: float = DEFAULTS.filter.filter_support) -> SafetyFilter:
    """The filter of ``--safety_filter kind`` for ``env``.

    Raises:
      FilterError: the env has no MuJoCo model of the Point robot (``env.mj_model``).
    """
    mj_model = getattr(env, "mj_model", None)
    if mj_model is None:
        raise FilterError(f"--safety_filter {kind}: the env {type(env).__name__} has no "
                          "mj_model, the robot model the filter reads")
    model = PointModel.from_mj_model(mj_model)
    field = (ClearanceField.from_shield(shield, threshold, support=support) if kind == "vae"
             else ClearanceField.oracle(env.maze))
    return SafetyFilter(model, field, margin=margin, points=points,
                        intervention_penalty=intervention_penalty, fallback=fallback,
                        online=online if kind == "vae" else None)


def from_config(f: FilterConfig, env, shield=None, online=None) -> SafetyFilter | None:
    """The filter of ``--safety_filter`` and its settings for ``env``, or None (``none``);
    with ``online`` (``--shield online``) the ``vae`` filter reads its unsafe set from the
    online shield's state.

    Raises:
      FilterError: the env lacks the robot model the filter reads.
    """
    if f.safety_filter == "auto":
        raise ValueError("--safety_filter auto is resolved by config.resolve first")
    if f.safety_filter == "none":
        return None
    return build(env, f.safety_filter, f.filter_threshold, f.filter_margin, f.filter_points,
                 f.intervention_penalty, f.filter_fallback, shield=shield, online=online,
                 support=f.filter_support)
