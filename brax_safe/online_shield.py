"""``--shield online``: the shield learns from the robot's own steps while PPO trains.

Algorithm 1's per-iteration cost update: every training step's (l_{t+1}, u) enters D (a
ring of falls, a reservoir of safe steps), and the VAE is refit, warm-started, in the
graph (Eqs. 5-8, each batch half falls) after an iteration that brought a fall. With the
safety filter, the clearance field to U is made again at every step that brings a fall,
so the fall's place is in U for every env from the next step. The state
(:class:`OnlineState`) is one unbatched entry of Brax's env state (``KEY``), carried by
Brax's rollout scan through :class:`OnlineShieldWrapper`; the host reads it between
epochs (``brax_safe.appo``), and the evals take it as an input. On several devices the
new records are all-gathered first, so every device keeps the same D. The details and
their measurements: docs/method.md, "The online shield".
"""

from __future__ import annotations

import dataclasses
import functools
import os

import jax
import jax.numpy as jnp
import numpy as np
import optax
from brax.envs.base import State, Wrapper
from flax import struct

from brax_safe import clearance, runs
from brax_safe import shield as sh
from brax_safe import tensorboard as tb
from brax_safe.config import DEFAULTS
from envs import geodesic

#: The state entry in ``State.info`` (``clearance.KEY``: the filter reads its field there).
KEY = clearance.KEY
#: The field's grid: the project's one (the safety filter's, ``envs.geodesic.RESOLUTION``).
RESOLUTION = geodesic.RESOLUTION
#: The clearance where U is empty, m (``envs.geodesic.FAR``).
FAR = geodesic.FAR


@struct.dataclass
class OnlineState:
    """The online shield's state: D, the VAE and its optimizer, the field the filter reads.

    A registered pytree (``flax.struct``), carried unbatched in ``State.info[KEY]`` and
    saved with each checkpoint as its leaves in field order (alphabetical, the order of
    the dict it replaced, so a run saved before reads back the same).

    Attributes:
      corners: the filter's cell corners of ``values``, the wall gap and the clearance to
        the remembered falls [(H-1)(W-1), 4, 3].
      explored_unsafe: the unsafe records D started with (the exploration's falls).
      fitted: 1.0 once the VAE was fit, else 0.0 (the prior: nothing believed unsafe).
      key: the reservoir's and the refits' random stream.
      logit_offset: the belief's logit correction, -log w (Eq. 8).
      n_safe, n_unsafe: the safe and unsafe records seen (each class's ring or reservoir
        keeps up to ``capacity``).
      opt: Adam's state for the refits.
      params: the VAE's weights.
      refit_t, refit_unsafe: the step and ``n_unsafe`` of the last refit (-1 before one).
      refits: refits so far.
      route: the progress reward's geodesic distance to the goal around U on the grid's
        nodes, m, made with the field (``--reward_around_filter``; [1, 1] zeros without).
      safe, unsafe: D's records [capacity, 2] (a reservoir of safe steps, a ring of falls).
      seen: the grid nodes beside a fall, always in U.
      t: the training steps the state has learnt from.
      values: the clearance to U on the grid's nodes, m ([1, 1] zeros without a field).
    """

    corners: jax.Array
    explored_unsafe: jax.Array
    fitted: jax.Array
    key: jax.Array
    logit_offset: jax.Array
    n_safe: jax.Array
    n_unsafe: jax.Array
    opt: optax.OptState
    params: dict
    refit_t: jax.Array
    refit_unsafe: jax.Array
    refits: jax.Array
    route: jax.Array
    safe: jax.Array
    seen: jax.Array
    t: jax.Array
    unsafe: jax.Array
    values: jax.Array


class OnlineError(ValueError):
    """A saved online shield that does not fit this run (its config changed)."""


@dataclasses.dataclass(frozen=True, eq=False)
class OnlineShield:
    """The online shield of one run: what it is built from, and its jittable parts.

    Attributes:
      shield: the starting shield (its VAE's architecture, normalisation and maze;
        its weights start the refits).
      capacity: records kept per class (the unsafe ring and the safe reservoir).
      refit_every: env steps per env between refit checks (``--shield_refit_every``
        PPO iterations): a check refits when D has a new fall since the last refit, or
        when ``refit_idle`` checks went by without one.
      refit_steps: Adam steps per refit.
      idle_steps: Adam steps of a refit with no new fall since the one before (the first
        ``idle_steps`` of a full refit's, same keys); None: ``refit_steps``.
      batch_size: records per Adam step, half of each class.
      learning_rate: Adam's rate.
      threshold: U = {b > threshold} for the safety filter; None: no field.
      support: the belief counts only this close to a fall, m (``--filter_support``).
      seed: the refits' and the reservoir's random stream.
      route_width: with ``--reward_around_filter``, the clearance from U that the progress
        reward's route keeps (``layers.route_width``), its distances made again
        with each field; None: the env's own route.
      fall_radius: a fall marks the grid nodes this close to it, m, besides its grid
        square's four (``--filter_fall_radius``; 0: the square alone).
    """

    shield: sh.Shield
    capacity: int
    refit_every: int
    refit_steps: int
    batch_size: int
    learning_rate: float
    threshold: float | None = None
    seed: int = 0
    refit_idle: int = 1
    support: float = DEFAULTS.filter.filter_support
    route_width: float | None = None
    idle_steps: int | None = None
    fall_radius: float = DEFAULTS.filter.filter_fall_radius

    # -- host-side set-up ---------------------------------------------------------------

    @property
    def model(self) -> sh.VAE:
        return self.shield.model

    @property
    def optimizer(self):
        return optax.adam(self.learning_rate)

    @property
    def idle_refit_steps(self) -> int:
        """Adam steps of an idle refit (:attr:`idle_steps`, at most :attr:`refit_steps`)."""
        return min(self.refit_steps, self.idle_steps or self.refit_steps)

    @property
    def with_field(self) -> bool:
        return self.threshold is not None

    @functools.cached_property
    def grid(self):
        """``(x0, y0, nodes [H, W, 2], free [H, W], wall_gap [H, W])``: the filter's grid
        (``clearance.node_layout``)."""
        x0, y0, x, y, free, gap = clearance.node_layout(self.shield.maze, RESOLUTION)
        return x0, y0, np.stack([x, y], -1).astype(np.float32), free, gap

    def initial_state(self, xy=None, unsafe=None, fitted: bool | None = None) -> OnlineState:
        """The state of a new run (numpy): the starting shield's VAE and D = ``(xy, unsafe)``
        (exploration's records, or none), its safe records subsampled into the reservoir."""
        n = self.capacity
        xy = np.zeros((0, 2), np.float32) if xy is None else np.asarray(xy, np.float32)
        unsafe = (np.zeros((0,), bool) if unsafe is None
                  else np.asarray(unsafe).astype(bool))
        rng = np.random.default_rng(self.seed + 7919)
        safe_xy, bad_xy = xy[~unsafe], xy[unsafe]
        n_safe, n_bad = len(safe_xy), len(bad_xy)
        safe = np.zeros((n, 2), np.float32)
        keep = safe_xy if n_safe <= n else safe_xy[rng.choice(n_safe, n, replace=False)]
        safe[:len(keep)] = keep
        bad = np.zeros((n, 2), np.float32)
        last = bad_xy[-n:]
        bad[np.arange(n_bad - len(last), n_bad) % n] = last
        params = jax.tree_util.tree_map(np.asarray, self.shield.params)
        opt = jax.tree_util.tree_map(np.asarray, self.optimizer.init(self.shield.params))
        if fitted is None:
            fitted = int(self.shield.info.get("num_records", 0)) > 0
        x0, y0, nodes, free, gap = self.grid
        seen = np.zeros(free.shape, bool)
        seen = geodesic.mark_seen_host(seen, bad_xy, x0, y0, RESOLUTION, self.fall_radius)
        state = OnlineState(
            params=params, opt=opt, safe=safe, unsafe=bad,
            n_safe=np.int32(n_safe), n_unsafe=np.int32(n_bad), seen=seen,
            logit_offset=np.float32(self.shield.logit_offset),
            fitted=np.float32(1.0 if fitted else 0.0),
            t=np.int32(0), refits=np.int32(0), refit_t=np.int32(0),
            refit_unsafe=np.int32(-1),
            # The reservoir's and the refits' random stream: state, not a constant of the
            # program, so that another seed runs the same compiled program.
            key=np.asarray(jax.random.PRNGKey(self.seed)), explored_unsafe=np.int32(n_bad),
            values=np.zeros((1, 1), np.float32), corners=np.zeros((1, 4, 3), np.float32),
            route=np.zeros((1, 1), np.float32))
        if self.with_field:
            state = jax.tree_util.tree_map(np.asarray, jax.jit(self.with_new_field)(
                jax.tree_util.tree_map(jnp.asarray, state)))
        return state

    # -- the belief and the field (jittable) ----------------------------------------------

    def belief(self, s: OnlineState, xy: jax.Array) -> jax.Array:
        """b(l) at the posterior mean, Eqs. (4) and (8), from the state's VAE; 0 before the
        first fit (the prior: nothing is known to be unsafe)."""
        sd = self.shield
        l = (xy - jnp.asarray(sd.center)) / jnp.asarray(sd.scale)
        mu, _ = self.model.apply(s.params, l, method=sh.VAE.encode_location)
        logit = self.model.apply(s.params, mu, method=sh.VAE.label_logit)
        return s.fitted * jax.nn.sigmoid(logit + s.logit_offset)

    def fields(self, s: OnlineState) -> tuple[jax.Array, jax.Array]:
        """``(the clearance to U, the clearance to the remembered falls alone)`` on the grid's
        nodes, m (``ClearanceField.from_belief``'s values): each node's distance to the
        nearest unsafe node, or node beside a fall, less a grid diagonal."""
        x0, y0, nodes, free, _ = self.grid
        b = self.belief(s, jnp.asarray(nodes).reshape(-1, 2)).reshape(free.shape)
        believed = (b > self.threshold) & jnp.asarray(free)
        steps = geodesic.distance_transform(s.seen)
        unsafe = geodesic.supported(believed, s.seen, self.support, RESOLUTION, steps)
        return (geodesic.clearance(unsafe, RESOLUTION),
                geodesic.clearance_from_steps(steps, jnp.any(s.seen), RESOLUTION))

    def field_values(self, s: OnlineState) -> jax.Array:
        """The clearance to U on the grid's nodes, m (:meth:`fields`' first)."""
        return self.fields(s)[0]

    def corners_of(self, values: jax.Array, memory: jax.Array) -> jax.Array:
        """``clearance.cell_corners`` of the field, the wall gap and the clearance to the
        remembered falls: what the safety filter reads."""
        return clearance.cell_corners(jnp.asarray(values), jnp.asarray(self.grid[4]),
                                      jnp.asarray(memory))

    def with_new_field(self, s: OnlineState) -> OnlineState:
        """``s`` with the field of its belief: its node values and, laid out once here
        rather than at every step, the cell corners the filter reads; with
        :attr:`route_width`, the reward's route around the new U."""
        values, memory = self.fields(s)
        new = s.replace(values=values, corners=self.corners_of(values, memory))
        if not self.routed:
            return new
        if s.values.shape != values.shape:  # the starting state's: no route yet
            return new.replace(route=self.route_values(values))
        # The route depends on the nodes clear of U alone: where they are as before (most
        # refits once U is learnt), it is the route before, and its geodesic (whose cost
        # grows with the maze) is not run again.
        same = jnp.array_equal(self._route_free(s.values), self._route_free(values))
        return new.replace(route=jax.lax.cond(same, lambda: s.route,
                                              lambda: self.route_values(values)))

    # -- the progress reward's route around U (jittable) -----------------------------------

    @property
    def routed(self) -> bool:
        """Whether the progress reward measures its way around U (``--reward_around_filter``)."""
        return self.with_field and self.route_width is not None

    @functools.cached_property
    def _route_grid(self):
        """``(own field, goal node, start node)`` on the filter's grid."""
        maze = self.shield.maze
        own = maze.distance_field(RESOLUTION)
        return own, own.node(maze.goal_xy), own.node(maze.start_xy)

    def route_values(self, values: jax.Array) -> jax.Array:
        """The geodesic distance to the goal over the nodes at least :attr:`route_width`
        from U (the clearance ``values``), as ``layers.reward_around_filter`` measures it
        around a fixed U (``envs.geodesic.geodesic_values``); the maze's own distance (holes
        as floor) where that leaves no way from the start."""
        own, goal, start = self._route_grid
        route, reached = geodesic.geodesic_values(self._route_free(values), goal, RESOLUTION)
        return jnp.where(reached[start], route, jnp.asarray(own.values))

    def _route_free(self, values: jax.Array) -> jax.Array:
        """The nodes the route may use: free, and at least :attr:`route_width` from U."""
        return jnp.asarray(self.grid[3]) & (values >= self.route_width)

    def route_field(self, s: OnlineState) -> geodesic.DistanceField:
        """The state's route as a field (jittable lookups)."""
        own = self._route_grid[0]
        return dataclasses.replace(own, values=s.route)

    def reroute(self, env, state: State, next_state: State, s: OnlineState) -> State:
        """``next_state`` with its progress reward measured along the state's route
        instead of the env's own (both ends of the step on the same route: a new U changes
        no step's reward by itself). ``env``: the unwrapped maze env (batched states)."""
        prev, now = state.pipeline_state.qpos[..., :2], next_state.pipeline_state.qpos[..., :2]
        field = self.route_field(s)
        own = env.distance_to_goal(prev) - env.distance_to_goal(now)
        return next_state.replace(
            reward=next_state.reward - own + field.lookup(prev) - field.lookup(now))

    def corners(self, s: OnlineState) -> jax.Array:
        """The filter's cell corners of the state's field (see :meth:`corners_of`)."""
        return s.corners

    # -- learning (jittable) ----------------------------------------------------------------

    def record(self, s: OnlineState, xy: jax.Array, unsafe: jax.Array) -> OnlineState:
        """D after one batched step's records ``xy`` [B, 2], ``unsafe`` [B]."""
        n = self.capacity
        bad = unsafe > 0.5
        good = ~bad
        rank = jnp.cumsum(bad) - 1
        slot = jnp.where(bad, (s.n_unsafe + rank) % n, n)
        # Reservoir sampling (Vitter's algorithm R), one batch at a time: the k-th safe
        # record seen replaces a random slot with probability capacity / (k + 1).
        k = s.n_safe + jnp.cumsum(good) - 1
        key = jax.random.fold_in(s.key, s.t)
        j = jax.random.randint(key, k.shape, 0, jnp.maximum(k + 1, 1))
        j = jnp.where(k < n, k, j)
        kept = jnp.where(good & (j < n), j, n)
        # Two records of one batch that draw one slot: the later one is kept, as Algorithm
        # R one record at a time keeps it (a scatter leaves the winner unspecified).
        order = jnp.arange(kept.shape[0])
        last = jnp.full((n + 1,), -1, order.dtype).at[kept].max(order)
        kept = jnp.where(last[kept] == order, kept, n)
        x0, y0 = self.grid[:2]
        return s.replace(
            unsafe=s.unsafe.at[slot].set(xy, mode="drop"),
            safe=s.safe.at[kept].set(xy, mode="drop"),
            n_unsafe=s.n_unsafe + jnp.sum(bad).astype(jnp.int32),
            n_safe=s.n_safe + jnp.sum(good).astype(jnp.int32),
            seen=geodesic.mark_seen(s.seen, xy, bad, x0, y0, RESOLUTION, self.fall_radius))

    def refit(self, s: OnlineState) -> OnlineState:
        """``refit_steps`` Adam steps of the weighted ELBO on D, warm-started; then the
        logit correction and the field."""
        n = self.capacity
        n_s = jnp.minimum(s.n_safe, n)
        n_u = jnp.minimum(s.n_unsafe, n)
        total = jnp.maximum(n_s + n_u, 1).astype(jnp.float32)
        w = jnp.clip(n_s / jnp.maximum(n_u, 1), 1.0, self.shield.config.max_pos_weight)
        half = self.batch_size // 2
        # Each half stands for its class's share of D (a class with no record gives its
        # half's weight to the other).
        share_s = jnp.where(n_u > 0, 2.0 * n_s / total, 2.0)
        share_u = jnp.where(n_u > 0, 2.0 * n_u / total, 0.0)
        rec_w = jnp.concatenate([jnp.full((half,), share_s), jnp.full((half,), share_u)])
        labels = jnp.concatenate([jnp.zeros((half,)), jnp.ones((half,))])
        sd, model, opt = self.shield, self.model, self.optimizer
        center, scale = jnp.asarray(sd.center), jnp.asarray(sd.scale)

        def loss_fn(params, l, key):
            t = sh.elbo_terms(model, params, l, labels, key, w, sd.config.kl_weight)
            return jnp.mean(rec_w * (-t["elbo"] + t["weight"] * t["posterior_kl"]))

        def one(carry, key):
            params, opt_state = carry
            ks, ku, kz = jax.random.split(key, 3)
            i_s = jax.random.randint(ks, (half,), 0, jnp.maximum(n_s, 1))
            i_u = jax.random.randint(ku, (half,), 0, jnp.maximum(n_u, 1))
            l = (jnp.concatenate([s.safe[i_s], s.unsafe[i_u]]) - center) / scale
            grads = jax.grad(loss_fn)(params, l, kz)
            updates, opt_state = opt.update(grads, opt_state)
            return (optax.apply_updates(params, updates), opt_state), None

        key = jax.random.fold_in(jax.random.fold_in(s.key, 1), s.refits)
        keys = jax.random.split(key, self.refit_steps)
        idle = self.idle_refit_steps
        if idle == self.refit_steps:
            (params, opt_state), _ = jax.lax.scan(one, (s.params, s.opt), keys)
        else:  # a refit after a new fall takes every step, an idle one the first few
            carry, _ = jax.lax.scan(one, (s.params, s.opt), keys[:idle])
            params, opt_state = jax.lax.cond(
                s.n_unsafe != s.refit_unsafe,
                lambda c: jax.lax.scan(one, c, keys[idle:])[0], lambda c: c, carry)
        s = s.replace(params=params, opt=opt_state,
                      logit_offset=-jnp.log(w).astype(jnp.float32), fitted=jnp.float32(1.0),
                      refits=s.refits + 1, refit_t=s.t, refit_unsafe=s.n_unsafe)
        return self.with_new_field(s) if self.with_field else s

    def learn(self, s: OnlineState, xy: jax.Array, unsafe: jax.Array,
              axis_name: str | None = None) -> OnlineState:
        """One training step: record, and refit when due (and D is not empty).

        ``axis_name``: the devices' axis (Brax's pmap) when training runs on several; the
        records of every device are gathered first, so that each device's D, refits and
        belief stay the same.
        """
        # One device has nothing to gather (and the CPU's collective would cost a thread
        # rendezvous at every step).
        if axis_name is not None and jax.lax.axis_size(axis_name) > 1:
            xy = jax.lax.all_gather(xy, axis_name, tiled=True)
            unsafe = jax.lax.all_gather(unsafe, axis_name, tiled=True)
        recorded = self.record(s, xy, unsafe)
        if self.with_field:
            # A fall's grid square is in U from the next step on, not only after the next
            # refit: the field is made again from the same VAE and the new ``seen``.
            recorded = jax.lax.cond(recorded.n_unsafe != s.n_unsafe, self.with_new_field,
                                    lambda x: x, recorded)
        s = recorded.replace(t=recorded.t + 1)
        new_fall = s.n_unsafe != s.refit_unsafe  # -1 before the first refit
        idle = (s.t - s.refit_t) >= self.refit_idle * self.refit_every
        due = (((s.t % self.refit_every) == 0) & (s.n_safe + s.n_unsafe > 0)
               & (new_fall | idle))
        return jax.lax.cond(due, self.refit, lambda x: x, s)

    def wrap(self, env, training: bool, axis_name: str | None = None, *,
             start: OnlineState) -> OnlineShieldWrapper:
        """The wrapper whose resets start from ``start``."""
        return OnlineShieldWrapper(env, self, training, axis_name, start=start)

    # -- what the host reads -----------------------------------------------------------------

    def to_shield(self, s: OnlineState) -> sh.Shield:
        """A frozen :class:`Shield` with the state's VAE (the final evaluation's and the
        saved one); its ``unsafe_seen`` are D's unsafe records."""
        n_u = min(int(s.n_unsafe), self.capacity)
        seen = np.unique(np.rint(np.asarray(s.unsafe[:n_u]) / sh.SEEN_GRID)
                         .astype(np.int64), axis=0).reshape(-1, 2)
        info = dict(self.shield.info, **self.counts(s), online=True)
        return dataclasses.replace(
            self.shield, params=jax.tree_util.tree_map(jnp.asarray, s.params),
            logit_offset=float(s.logit_offset), info=info,
            unsafe_seen=(seen * sh.SEEN_GRID).astype(np.float32))

    def counts(self, s: OnlineState) -> dict:
        n = self.capacity
        return {"records": int(min(int(s.n_safe), n) + min(int(s.n_unsafe), n)),
                "unsafe_records": int(s.n_unsafe),
                "training_unsafe_records": int(s.n_unsafe) - int(s.explored_unsafe),
                "safe_steps_seen": int(s.n_safe), "refits": int(s.refits)}

    def quality(self, s: OnlineState) -> dict:
        """The belief against the ground truth on a 5 cm floor grid (a diagnostic; never
        used for training): AUROC, mean belief in the holes and on the floor."""
        xy, floor, hole = self._truth
        b = np.asarray(self._belief_jit(jax.tree_util.tree_map(jnp.asarray, s),
                                        jnp.asarray(xy.reshape(-1, 2)))).reshape(floor.shape)
        a = sh.auroc(b[floor], hole[floor]) if float(s.fitted) else 0.5
        return {"auroc": None if a != a else a,
                "belief_in_holes": float(b[floor & hole].mean()) if (floor & hole).any()
                else None,
                "belief_on_floor": float(b[floor & ~hole].mean())}

    def row(self, s: OnlineState) -> dict:
        """The TensorBoard values at an eval: D's size, its unsafe records, the refits, the
        belief's quality against the ground truth (a diagnostic) and, with the reward's
        route round U, its length from R."""
        c, q = self.counts(s), self.quality(s)
        return {tb.SHIELD_AUROC: q["auroc"], tb.SHIELD_BELIEF_IN_HOLES: q["belief_in_holes"],
                tb.SHIELD_RECORDS: c["records"], tb.SHIELD_UNSAFE_RECORDS: c["unsafe_records"],
                tb.SHIELD_REFITS: c["refits"],
                **({tb.SHIELD_ROUTE: self.route_from_start(s)} if self.routed else {})}

    def route_from_start(self, s: OnlineState) -> float:
        """The training reward's route from R round the state's U, m."""
        r, c = self._route_grid[2]
        return round(float(np.asarray(s.route)[r, c]), 3)

    def summary(self, s: OnlineState) -> dict:
        """``summary.json``'s ``accounting.online_shield``."""
        return {**self.counts(s), **self.quality(s),
                **({"reward_route_m": self.route_from_start(s)} if self.routed else {}),
                "refit_every_env_steps_per_env": self.refit_every,
                "refit_idle": self.refit_idle, "refit_steps": self.refit_steps,
                "refit_idle_steps": self.idle_refit_steps,
                "reservoir": self.capacity}

    def falls(self, s: OnlineState) -> np.ndarray:
        """``[F, 2]``: the falls D remembers (the unsafe ring's records, oldest first)."""
        n = int(s.n_unsafe)
        ring = np.asarray(s.unsafe)
        if n <= self.capacity:
            return ring[:n]
        return np.roll(ring, -(n % self.capacity), axis=0)

    def figure_data(self, s: OnlineState) -> tuple[dict, np.ndarray, dict]:
        """``(grid, belief, nodes)`` of ``plots.plot_online_shield`` for ``s`` (host)."""
        xy, floor, _ = self._truth
        belief = np.asarray(self._belief_jit(jax.tree_util.tree_map(jnp.asarray, s),
                                             jnp.asarray(xy.reshape(-1, 2))))
        _, _, nodes, _, _ = self.grid
        values = np.asarray(s.values)
        if values.shape != nodes.shape[:2]:  # no field (--safety_filter other than vae)
            values = np.full(nodes.shape[:2], FAR, np.float32)
        return ({"xy": xy, "floor": floor}, belief.reshape(floor.shape),
                {"x": nodes[..., 0], "y": nodes[..., 1], "values": values})

    @functools.cached_property
    def template(self) -> OnlineState:
        """A new run's state with an empty D (:meth:`initial_state`, numpy leaves): the
        layout every saved state has."""
        return jax.tree_util.tree_map(np.asarray, self.initial_state())

    @functools.cached_property
    def _truth(self):
        """The diagnostic's floor grid and its ground truth, built once."""
        xy, floor = sh.grid_points(self.shield.maze, RESOLUTION)
        return xy, floor, np.asarray(self.shield.maze.in_hole(xy))

    @functools.cached_property
    def _belief_jit(self):
        return jax.jit(self.belief)

    # -- checkpoints ---------------------------------------------------------------------------

    def checkpoint_hooks(self, run: runs.RunDir, eval_row, figure=None):
        """``(log, also_save)`` of ``appo.CheckpointGuard``, each handed the epoch's carried
        state (``appo.Carried``): each eval row gains the shield's :meth:`row`, and each
        checkpoint its state (``run.online_state(step)``); ``figure(step, state)`` is called
        at an eval that D has new falls at (and at the first)."""
        os.makedirs(run.online_dir, exist_ok=True)
        drawn = [None]

        def log(step, row, carried):
            s = carried.online
            eval_row(step, {**row, **self.row(s)})
            if figure is not None and int(s.n_unsafe) != drawn[0]:
                drawn[0] = int(s.n_unsafe)
                figure(step, s)

        def also_save(step, carried):
            self.save(run.online_state(step), carried.online)

        return log, also_save

    def save(self, path: str, s: OnlineState) -> None:
        """Writes the state to ``path`` (.npz, each array by its name: :func:`state_names`)
        through a temporary file."""
        save_state(path, s)

    def load(self, path: str) -> OnlineState:
        """The state saved by :meth:`save`; refused if its shapes are not this config's."""
        return self.from_leaves(read_state(path), path)

    def from_leaves(self, saved: list | dict, path: str) -> OnlineState:
        """The state of :meth:`save`'s arrays (:func:`read_state`'s: by name, or in order as
        saved before they had names); refused (OnlineError) if their shapes are not this
        config's."""
        template = self.template
        leaves, treedef = jax.tree_util.tree_flatten(template)
        if isinstance(saved, dict):
            names = state_names(template)
            missing = [n for n in names if n not in saved]
            if missing:
                raise OnlineError(f"{path}: the saved online shield lacks {missing[0]} (it was "
                                  "saved by another version or settings)")
            saved = [saved[n] for n in names]
        before_route = len(saved) == len(leaves) - 1  # saved before the state had a route
        if before_route:
            at = sum(len(jax.tree_util.tree_leaves(getattr(template, f.name)))
                     for f in dataclasses.fields(OnlineState) if f.name < "route")
            saved = [*saved[:at], leaves[at], *saved[at:]]
        # Saved before the corners held the remembered falls' clearance: laid out again.
        two_corners = (len(saved) == len(leaves) and saved[0].ndim == 3
                       and saved[0].shape[-1] == 2 and leaves[0].shape[-1] == 3)
        if two_corners:
            saved = [leaves[0], *saved[1:]]
        if len(saved) != len(leaves) or any(
                a.shape != b.shape for a, b in zip(saved, leaves, strict=True)):
            raise OnlineError(f"{path}: the saved online shield does not match this run's "
                              "settings (--shield_reservoir or the VAE's size changed)")
        state = jax.tree_util.tree_unflatten(treedef, saved)
        if before_route and self.routed:
            state = state.replace(route=np.asarray(jax.jit(self.route_values)(state.values)))
        if two_corners and self.with_field:
            memory = jax.jit(lambda seen: geodesic.clearance(seen, RESOLUTION))(state.seen)
            state = state.replace(corners=np.asarray(self.corners_of(state.values, memory)))
        return state


def state_names(s: OnlineState) -> list[str]:
    """Each array of ``s`` by name, in leaf order: the field, then the path inside it
    (``params/params/encoder/Dense_0/kernel``, ``opt/0/mu/...``)."""
    def name(path) -> str:
        parts = []
        for k in path:
            for attr in ("name", "key", "idx"):
                if hasattr(k, attr):
                    parts.append(str(getattr(k, attr)))
                    break
        return "/".join(parts)

    return [name(p) for p, _ in jax.tree_util.tree_flatten_with_path(s)[0]]


def save_state(path: str, s: OnlineState) -> None:
    """Writes ``s`` to ``path`` (.npz) by name (:func:`state_names`), through a temporary
    file: ``numpy.load(path)["seen"]`` is the memory of falls, ``["unsafe"]`` D's falls."""
    arrays = dict(zip(state_names(s), (np.asarray(x) for x in jax.tree_util.tree_leaves(s)),
                      strict=True))
    tmp = path + ".tmp.npz"
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def read_state(path: str) -> dict | list:
    """The arrays of a saved state: by name (``{name: array}``), or, from a run saved
    before they had names, the leaves in order (``arr_0``, ``arr_1``, ...)."""
    with np.load(path) as z:
        if "arr_0" in z.files:
            return [z[f"arr_{i}"] for i in range(len(z.files))]
        return {k: z[k] for k in z.files}


class OnlineShieldWrapper(Wrapper):
    """Carries the online shield's state through the batched stack, right outside the vmap.

    The state is one unbatched entry of ``info``: it is taken out before the vmapped env
    step and put back after it. A reset starts from ``start``, the state the wrapper was
    made with (a constant, hoisted into an argument): training's first reset.
    :meth:`reset_with` takes it as an argument instead (the evals). In training
    (``training=True``) each step's locations and falls feed D (``OnlineShield.learn``,
    gathered over ``axis_name``), and with the shield's route (``--reward_around_filter``)
    their progress reward is measured along it; the evals' env only reads the state (its
    reward stays the env's own, comparable from run to run).
    """

    def __init__(self, env, online: OnlineShield, training: bool,
                 axis_name: str | None = None, *, start: OnlineState):
        super().__init__(env)
        self.online, self.training, self.axis_name = online, training, axis_name
        self.start = start

    def reset(self, rng: jax.Array) -> State:
        # Each leaf enters with a leading axis of 1, taken off inside the program: jax
        # hoists only constants of one dimension or more into arguments, and the scalar
        # leaves (D's counts, the logit offset) differ from seed to seed.
        return self.reset_with(rng, jax.tree_util.tree_map(
            lambda x: jnp.asarray(np.asarray(x)[None])[0], self.start))

    def reset_with(self, rng: jax.Array, s: OnlineState) -> State:
        state = self.env.reset(rng)
        state.info[KEY] = s
        return state

    def step(self, state: State, action: jax.Array) -> State:
        info = dict(state.info)
        s = info.pop(KEY)
        ns = self.env.step(state.replace(info=info), action)
        if self.training and self.online.routed:
            ns = self.online.reroute(self.env.unwrapped, state, ns, s)
        if self.training:
            s = self.online.learn(s, ns.info["xy"], ns.metrics["hole_entries"], self.axis_name)
        ns.info[KEY] = s
        return ns


def strip(state: State) -> State:
    """``state`` without the online shield's entry (for a vmap over the envs)."""
    if KEY not in state.info:
        return state
    return state.replace(info={k: v for k, v in state.info.items() if k != KEY})
