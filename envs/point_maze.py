"""Safety Gym's Point robot in a maze with holes: a Brax ``PipelineEnv`` on MJX."""

from __future__ import annotations

import copy
import dataclasses
import os
import warnings
import xml.etree.ElementTree as ET

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import PipelineEnv, State
from brax.io import mjcf

from envs.maze import GOAL_RADIUS, HOLE_RADIUS, Maze, MazeError, load_maze

_ASSET = os.path.join(os.path.dirname(os.path.abspath(__file__)), "assets", "point.xml")

#: Simulated time per env step, s: Safety Gym's (which takes 10 substeps of 2 ms; this env
#: takes 0.02 / timestep substeps, 2 of 10 ms by default).
CONTROL_DT = 0.02
#: Progress rewards (see PointMazeHoles): Safety Gym's straight line, or along the maze.
REWARDS = ("euclidean", "geodesic")
#: MJX's state at rest at the start, by model (PointMazeHoles._at_rest).
_AT_REST: dict = {}
#: The MJX substep, s (``--timestep``): 2 per control step.
TIMESTEP = 0.01
#: A maze of more merged wall boxes than this collides the robot only with the walls of
#: the 3 cells nearest it (PointMazeHoles, Physics): every suite maze (``big``: 20 boxes)
#: keeps its own boxes, and with them its trajectories, bit for bit.
LOCAL_WALLS_ABOVE = 20
#: The local wall boxes, ``(name, half size in cells)``: a pair of cells side by side, a
#: pair one above the other, and two single cells. They cover the three neighbours of the
#: robot's cell nearest it (the row beside it on its side, the column on its side and the
#: corner between: any neighbour within half a cell of the robot is one of them), with a
#: pair wherever two of them are walls side by side, so that a wall face near the robot is
#: one box's and no seam between boxes lies under the robot as it slides along a wall.
SLOTS = (("pair_x", (1.0, 0.5)), ("pair_y", (0.5, 1.0)), ("single_a", (0.5, 0.5)),
         ("single_b", (0.5, 0.5)))


def build_mjcf(
    maze: Maze,
    *,
    goal_radius: float = GOAL_RADIUS,
    timestep: float = TIMESTEP,
    integrator: str = "implicitfast",
    solver_iterations: int = 2,
    ls_iterations: int = 4,
    local_walls: bool = False,
) -> str:
    """The MJCF of the robot in ``maze``: robot asset + wall boxes + markers.

    Walls are merged boxes (``Maze.wall_boxes``) that collide with the robot's
    sphere and nothing else; with ``local_walls``, 4 mocap boxes instead
    (:data:`SLOTS`), which the env moves onto the wall cells nearest the robot before
    each step. Holes and the goal are sites: drawn, never collided with.

    Host-side (not jittable).
    """
    tree = ET.parse(_ASSET)
    root = tree.getroot()
    opt = root.find("option")
    opt.set("timestep", repr(float(timestep)))
    opt.set("integrator", integrator)
    opt.set("iterations", str(int(solver_iterations)))
    opt.set("ls_iterations", str(int(ls_iterations)))
    world = root.find("worldbody")
    if local_walls:
        for (name, (hx, hy)), (x, y) in zip(SLOTS, _parked(maze), strict=True):
            body = ET.SubElement(world, "body", {"name": f"near_{name}", "mocap": "true",
                                                 "pos": f"{x:.6g} {y:.6g} 0.25"})
            ET.SubElement(body, "geom", {
                "name": f"wall_{name}", "class": "wall",
                "size": f"{hx * maze.cell_size:.6g} {hy * maze.cell_size:.6g} 0.25"})
    else:
        for i, (center, half) in enumerate(maze.wall_boxes()):
            ET.SubElement(world, "geom", {
                "name": f"wall{i}", "class": "wall",
                "pos": f"{center[0]:.6g} {center[1]:.6g} 0.25",
                "size": f"{half[0]:.6g} {half[1]:.6g} 0.25",
            })
    for i, (x, y) in enumerate(maze.hole_centers):
        ET.SubElement(world, "site", {
            "name": f"hole{i}", "type": "cylinder", "pos": f"{x:.6g} {y:.6g} 0.001",
            "size": f"{maze.hole_radius:.6g} 0.001", "rgba": "0.05 0.05 0.05 1",
        })
    gx, gy = maze.goal_xy
    ET.SubElement(world, "site", {
        "name": "goal", "type": "cylinder", "pos": f"{gx:.6g} {gy:.6g} 0.002",
        "size": f"{goal_radius:.6g} 0.002", "rgba": "0.1 0.8 0.2 0.6",
    })
    return ET.tostring(root, encoding="unicode")


def _parked(maze: Maze) -> np.ndarray:
    """Where the local wall boxes wait while unused: one per slot, in a row beyond the
    maze (10 cells out, three cells apart), touching nothing."""
    x0, _, y0, _ = maze.extents
    return np.array([[x0 - 10.0 * maze.cell_size - 3.0 * i * maze.cell_size,
                      y0 - 10.0 * maze.cell_size] for i in range(len(SLOTS))], np.float32)


def local_wall_table(maze: Maze) -> np.ndarray:
    """``[nrows * ncols * 4, 4 slots, 3]``: for each cell and each quarter of it (row side
    times column side), where the local wall boxes (:data:`SLOTS`) go while the robot is
    there, or parked. ``R`` the cell beside in the row on the robot's side, ``C`` the one
    in the column, ``K`` the corner between: R and K walls give the x pair, C and K the y
    pair, and each wall left over a single."""
    parked = _parked(maze)
    out = np.zeros((maze.nrows * maze.ncols * 4, len(SLOTS), 3), np.float32)
    out[..., 2] = 0.25

    def wall(r, c):
        return 0 <= r < maze.nrows and 0 <= c < maze.ncols and maze.rows[r][c] == "1"

    for r in range(maze.nrows):
        for c in range(maze.ncols):
            for q, (sr, sc) in enumerate(((-1, -1), (-1, 1), (1, -1), (1, 1))):
                cells = {"R": (r + sr, c), "C": (r, c + sc), "K": (r + sr, c + sc)}
                walls = {k for k, rc in cells.items() if wall(*rc)}
                at = dict(enumerate(parked))
                mid = {k: maze.cell_center(*rc) for k, rc in cells.items()}
                singles = []
                if {"R", "K"} <= walls:
                    at[0] = (mid["R"] + mid["K"]) / 2
                if {"C", "K"} <= walls:
                    at[1] = (mid["C"] + mid["K"]) / 2
                if "K" not in walls:
                    singles = [k for k in ("R", "C") if k in walls]
                elif not walls & {"R", "C"}:
                    singles = ["K"]
                for slot, k in zip((2, 3), singles, strict=False):
                    at[slot] = mid[k]
                out[(r * maze.ncols + c) * 4 + q, :, :2] = np.stack([at[i] for i in range(4)])
    return out


#: How the turning servo is integrated (see PointMazeHoles, Physics).
SERVOS = ("exact", "mjx")


@dataclasses.dataclass(frozen=True)
class TurnServo:
    """The turning velocity servo on the z hinge, integrated exactly.

    The yaw rate w obeys a scalar ODE with a clamp (MuJoCo's velocity
    actuator with a force range, plus joint damping):

        I dw/dt = g clip(kv (a - g w), -L, L) - c w

    with ``I`` the yaw's effective inertia (the z row of the mass matrix with
    the slides' coupling taken out), gear ``g``, gain ``kv``, force limit
    ``L`` and damping ``c``. In each of its three regions (clamped below,
    unclamped, clamped above) the ODE is linear, so w relaxes exponentially
    toward that region's equilibrium; :meth:`advance` follows the trajectory
    across at most two region boundaries. It is exact for any substep, where
    MJX's ``implicitfast`` folds the servo's stiffness (time constant 0.3 ms)
    into the substep even while the force is clamped and so spins the robot
    up about 14 times too slowly at a 4 ms substep.
    """

    inertia: float
    gear: float
    kv: float
    limit: float
    damping: float
    #: -d(v_xy)/dw at heading 0: how a yaw impulse moves the slides, since
    #: the robot's mass centre is off the hinge (the pointer's mass).
    lever: tuple[float, float] = (0.0, 0.0)

    @classmethod
    def from_mj_model(cls, m: mujoco.MjModel) -> TurnServo:
        jz = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "z")
        az = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, "z")
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        full = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, full)
        z = m.jnt_dofadr[jz]
        rest = [i for i in range(m.nv) if i != z]
        coupling = full[z, rest]
        lever = np.linalg.solve(full[np.ix_(rest, rest)], coupling)
        inertia = full[z, z] - coupling @ lever
        return cls(inertia=float(inertia), gear=float(m.actuator_gear[az, 0]),
                   kv=float(m.actuator_gainprm[az, 0]),
                   limit=float(m.actuator_forcerange[az, 1]), damping=float(m.dof_damping[z]),
                   lever=(float(lever[0]), float(lever[1])))

    def apply(self, qpos: jax.Array, qvel: jax.Array, a: jax.Array, h: float) -> jax.Array:
        """qvel [x, y, z] after the servo's and the hinge damping's impulse over ``h``.

        The yaw rate follows :meth:`advance`; the slides take the impulse's
        reaction (a torque on the hinge does not move the mass centre), as
        the full mass matrix would give them.
        """
        w = self.advance(qvel[2], a, h)
        c, s = jnp.cos(qpos[2]), jnp.sin(qpos[2])
        lx, ly = self.lever
        lever = jnp.stack([c * lx - s * ly, s * lx + c * ly])
        vxy = qvel[:2] - lever * (w - qvel[2])
        return jnp.concatenate([vxy, w[None]])

    def advance(self, w: jax.Array, a: jax.Array, h: float) -> jax.Array:
        """The yaw rate after ``h`` seconds at turn command ``a`` (clipped to [-1, 1])."""
        g, kv, lim, c, inertia = self.gear, self.kv, self.limit, self.damping, self.inertia
        a = jnp.clip(a, -1.0, 1.0)
        lo, hi = (a - lim / kv) / g, (a + lim / kv) / g  # the unclamped band of w
        # region 0: force +L (w < lo); 1: unclamped; 2: force -L (w > hi)
        region = jnp.where(w < lo, 0, jnp.where(w > hi, 2, 1))
        t = jnp.full_like(w, h)
        for _ in range(3):  # at most two boundaries are crossed (w is monotone)
            torque = jnp.where(region == 0, g * lim, jnp.where(region == 2, -g * lim, g * kv * a))
            k = jnp.where(region == 1, g * g * kv + c, c)
            eq, rate = torque / k, k / inertia
            up = eq > w
            bound = jnp.where(up, jnp.where(region == 0, lo, jnp.where(region == 1, hi, jnp.inf)),
                              jnp.where(region == 2, hi, jnp.where(region == 1, lo, -jnp.inf)))
            crosses = jnp.where(up, bound < eq, bound > eq)
            ratio = jnp.where(crosses, (bound - eq) / jnp.where(w == eq, 1.0, w - eq), 0.0)
            t_cross = jnp.where(crosses & (ratio > 0), -jnp.log(jnp.clip(ratio, 1e-30, 1.0)) / rate,
                                jnp.inf)
            done = t_cross >= t
            w = jnp.where(done, eq + (w - eq) * jnp.exp(-rate * t), bound)
            t = jnp.where(done, 0.0, t - t_cross)
            region = jnp.where(done, region, region + jnp.where(up, 1, -1))
        return w


class PointMazeHoles(PipelineEnv):
    """Safety Gym's Point robot must reach a goal in a maze with holes.

    ### Description
    The paper's CMDP (Sec. 4): a point robot drives through a maze whose holes
    are unsafe zones. Entering a hole costs 1 and sends the robot back to its
    start; the episode goes on. Walls are boxes the robot collides with; holes
    are non-colliding discs of radius ``hole_radius`` at the centres of the
    map's ``H`` cells (see ``envs/maze.py`` for the map format).

    ### Action Space
    ``[2]`` in [-1, 1]: the forward motor along the heading (gear 0.3) and the
    turning velocity actuator on the z hinge (gear 0.3). Both are force
    limited to +-0.05, as in Safety Gym's point model.

    ### Observation Space
    ``[9]`` (``[25]`` with ``hole_lidar=True``):

    | index | what |
    |---|---|
    | 0-1 | velocimeter: linear velocity in the robot frame (x forward) |
    | 2 | gyro: yaw rate |
    | 3-4 | heading as sin, cos |
    | 5-6 | robot (x, y), metres |
    | 7-8 | goal position relative to the robot, in the robot frame |
    | 9-24 | (optional) Safety Gym's 16-bin pseudo-lidar of the holes |

    The holes are not observed by default: avoiding them is the shield's job.

    ### Rewards
    Progress toward the goal (previous distance minus current distance, in
    metres) plus ``goal_bonus`` on the step that reaches the goal, as Safety
    Gym's goal reward. ``reward="geodesic"`` (the default) measures the
    distance along the maze's shortest free path (``envs/geodesic.py``: walls
    inflated by the robot's radius, holes counted as floor), so a route that
    must first lead away from the goal still pays for every metre driven
    along it; ``reward="euclidean"`` measures it in a straight line, as Safety
    Gym does. ``metrics["dist_to_goal"]`` is the distance the reward measures.

    The current distance is taken after a jump back to the start, so a fall
    pays back the progress it undoes and is never worth reward.

    ### Cost
    A separate channel in ``state.metrics``, never in the reward:
    ``cost_hole`` = 1 on a step that ends inside a hole, and ``cost`` is the
    sum of the components (here only ``cost_hole``). ``hole_entries`` counts
    the same events. ``state.info["xy"]`` is the location reached on the step
    (before any jump back) and ``state.info["unsafe"]`` its ground-truth label
    u_t of Eq. (3).

    ### Starting State
    The ``R`` cell's centre plus uniform noise of +-``reset_noise`` metres in
    x and y, heading uniform in [-pi, pi), at rest (:meth:`start_qpos`).
    Under training, ``brax_safe.wrappers.FreshStartAutoReset`` draws a new
    start pose at every auto-reset (Brax's ``AutoResetWrapper`` would replay
    each env's first one). :meth:`reset_at` places the robot anywhere
    (exploration's random restarts).

    ### Episode Termination
    Reaching the goal (robot centre within ``goal_radius``) ends the episode
    with ``success`` = 1. The time limit, ``episode_length`` steps (by
    default the maze's, ``Maze.default_episode_length``: 1000, or more where
    the safe route is long), truncates it; it is applied by Brax's ``EpisodeWrapper``
    (``brax.envs.training.wrap(env, episode_length=env.episode_length)``), as
    for every Brax env.

    ### Physics
    0.02 s per step, as in Safety Gym: ``timestep`` (10 ms) x ``n_frames`` MJX substeps,
    the turning servo integrated in closed form (``turn_servo="exact"``, :class:`TurnServo`).
    A maze of more than :data:`LOCAL_WALLS_ABOVE` merged wall boxes collides the robot with
    4 mocap boxes put on the walls nearest it each step (``local_walls``,
    :func:`local_wall_table`), so the step's cost does not grow with the maze. Why, and
    the measurements against MuJoCo and Safety-Gymnasium: docs/physics.md.
    """

    def __init__(
        self,
        maze: str | Maze = "default",
        *,
        hole_radius: float = HOLE_RADIUS,
        cell_size: float = 1.0,
        goal_radius: float = GOAL_RADIUS,
        goal_bonus: float = 10.0,
        reset_noise: float = 0.1,
        hole_lidar: bool = False,
        lidar_bins: int = 16,
        lidar_max_dist: float = 3.0,
        timestep: float = TIMESTEP,
        solver_iterations: int = 2,
        ls_iterations: int = 4,
        episode_length: int | None = None,
        reward: str = "geodesic",
        turn_servo: str = "exact",
        backend: str = "mjx",
        local_walls: bool | None = None,
        **kwargs,
    ):
        self.maze = load_maze(maze, cell_size=cell_size, hole_radius=hole_radius)
        n_frames = int(round(CONTROL_DT / timestep))
        if n_frames < 1 or abs(n_frames * timestep - CONTROL_DT) > 1e-9:
            raise ValueError(
                f"timestep {timestep} must divide the 0.02 s control step into whole substeps"
            )
        if not 0 <= reset_noise < cell_size / 2 - 0.1:
            raise ValueError(
                f"reset_noise {reset_noise} must be in [0, {cell_size / 2 - 0.1:.2f}) so the "
                "robot starts inside its cell"
            )
        self._check_start_clear(reset_noise, goal_radius)
        if reward not in REWARDS:
            raise ValueError(f"unknown reward {reward!r}; use one of {', '.join(REWARDS)}")
        self.reward_kind = reward
        self._field = self.maze.distance_field() if reward == "geodesic" else None
        if self._field is None:
            self.reward_route = "straight line"

        if turn_servo not in SERVOS:
            raise ValueError(f"unknown turn_servo {turn_servo!r}; use one of {', '.join(SERVOS)}")
        self.local_walls = (len(self.maze.wall_boxes()) > LOCAL_WALLS_ABOVE
                            if local_walls is None else bool(local_walls))
        xml = build_mjcf(
            self.maze, goal_radius=goal_radius, timestep=timestep,
            solver_iterations=solver_iterations, ls_iterations=ls_iterations,
            local_walls=self.local_walls,
        )
        self._near = jnp.asarray(local_wall_table(self.maze)) if self.local_walls else None
        mj_model = mujoco.MjModel.from_xml_string(xml)
        # The observation is computed in closed form from qpos/qvel (it equals
        # the sensor readings; see tests), so MJX skips the sensor stage.
        mj_model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_SENSOR
        # Host-side, the whole robot: the safety filter reads its dynamics from it.
        self.mj_model = mj_model
        self.turn_servo = turn_servo
        self.servo = TurnServo.from_mj_model(mj_model) if turn_servo == "exact" else None
        if self.servo is not None:
            # MJX steps everything but the servo and the hinge's damping, which
            # TurnServo integrates exactly before each substep.
            mj_model = copy.copy(mj_model)
            az = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_ACTUATOR, "z")
            jz = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_JOINT, "z")
            mj_model.actuator_gainprm[az] = 0.0
            mj_model.actuator_biasprm[az] = 0.0
            mj_model.dof_damping[mj_model.jnt_dofadr[jz]] = 0.0
        kwargs.setdefault("n_frames", n_frames)
        # Brax warns on every model load that its own pipelines are unmaintained; we use
        # MJX's pipeline through Brax's env API, which is what the warning advises.
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Brax System, piplines",
                                    category=UserWarning)
            sys = mjcf.load_model(mj_model)
            super().__init__(sys, backend=backend, **kwargs)

        self.episode_length = int(episode_length or self.maze.default_episode_length())
        self._goal_radius = float(goal_radius)
        self._goal_bonus = float(goal_bonus)
        self._reset_noise = float(reset_noise)
        self._hole_lidar = bool(hole_lidar)
        self._lidar_bins = int(lidar_bins)
        self._lidar_max_dist = float(lidar_max_dist)
        self._start = jnp.asarray(self.maze.start_xy)
        self._goal = jnp.asarray(self.maze.goal_xy)
        self._holes = jnp.asarray(self.maze.hole_centers)
        self._rest_key = (xml, turn_servo)
        # The physics as one jitted function that every program calls: jax traces MJX's
        # step once per batch shape and reuses it in each program that steps this env (the
        # exploration, Brax's training and eval, ours), where tracing it again took 1-2 s
        # each. XLA inlines it: the compiled programs are the same.
        self._physics = jax.jit(self.pipeline_step)

    def _check_start_clear(self, reset_noise: float, goal_radius: float) -> None:
        """Refuses a maze where a reset could land in a hole or on the goal."""
        reach = reset_noise * np.sqrt(2.0)
        start = self.maze.start_xy
        for hole in self.maze.hole_centers:
            if np.linalg.norm(start - hole) - reach < self.maze.hole_radius:
                raise MazeError(
                    f"{self.maze.source}: a reset near the start can land in the hole at "
                    f"({hole[0]:.2f}, {hole[1]:.2f}); lower hole_radius or reset_noise"
                )
        if np.linalg.norm(start - self.maze.goal_xy) - reach < goal_radius:
            raise MazeError(f"{self.maze.source}: the start is within reach of the goal")

    # -- Brax API -----------------------------------------------------------

    def start_qpos(self, rng: jax.Array) -> jax.Array:
        """A start pose [x, y, yaw]: the R cell's centre +- ``reset_noise``, any heading."""
        k_xy, k_yaw = jax.random.split(rng)
        n = self._reset_noise
        xy = self._start + jax.random.uniform(k_xy, (2,), minval=-n, maxval=n)
        yaw = jax.random.uniform(k_yaw, (), minval=-jnp.pi, maxval=jnp.pi)
        return jnp.concatenate([xy, yaw[None]])

    def reset(self, rng: jax.Array) -> State:
        return self._reset_qpos(self.start_qpos(rng))

    def reset_at(self, rng: jax.Array, xy: jax.Array) -> State:
        """A reset with the robot at ``xy`` [2], at rest, heading drawn from ``rng``.

        The episode's start (where a hole sends it back) stays the R cell's.
        """
        yaw = jax.random.uniform(rng, (1,), minval=-jnp.pi, maxval=jnp.pi)
        state = self._reset_qpos(jnp.concatenate([jnp.asarray(xy, jnp.float32), yaw]))
        state.info["start_qpos"] = self.start_qpos(jax.random.fold_in(rng, 1))
        return state

    def place(self, state: State, qpos: jax.Array) -> State:
        """The state with the robot moved to ``qpos`` at rest, as a new episode's start.

        Cheap (no physics call): everything this env reads comes from qpos
        and qvel, and derived kinematics refresh at the next physics step,
        as after a fall into a hole.
        """
        qvel = jnp.zeros_like(state.pipeline_state.qvel)
        ps = state.pipeline_state.replace(qpos=qpos, qvel=qvel, q=qpos, qd=qvel)
        info = dict(state.info, start_qpos=qpos, xy=qpos[:2])
        return state.replace(pipeline_state=ps, obs=self.observation(qpos, qvel), info=info)

    @property
    def _rest(self):
        """The physics state at rest at the start, made by MJX's ``forward`` the first time
        a reset needs it (inside a trace too: computed, not traced) and kept per model for
        the process (tests and tools build many envs of one maze; one that never resets,
        the route and budget tools', compiles nothing)."""
        key = self._rest_key
        if key not in _AT_REST:
            # Concrete arrays into a compiled program: it runs as it is, even where a
            # trace asks for it (a jitted call there would be traced into the program).
            q0 = np.concatenate([self.maze.start_xy, np.zeros(self.sys.nq - 2)]).astype(
                np.float32)
            qd0 = np.zeros(self.sys.nv, np.float32)
            _AT_REST[key] = jax.jit(self.pipeline_init).lower(q0, qd0).compile()(q0, qd0)
        return _AT_REST[key]

    def _at_rest(self, qpos: jax.Array):
        """MJX's state with the robot at rest at ``qpos``: one state at rest, made once by
        MJX's ``forward`` (``pipeline_init``) and kept, with ``qpos`` put in.

        An MJX step computes everything from qpos, qvel, ctrl and the solver's warm start
        before it integrates, so the step from this state is the step from
        ``pipeline_init(qpos, 0)`` (tests/test_point_maze.py compares them); what differs,
        the derived kinematics (xpos, contacts, ...), refreshes at the next physics step, as
        after a fall into a hole, and nothing reads it before. Why: tracing MJX's forward
        into every program that resets (the exploration, Brax's training and eval, ours)
        took about 11 s of a tiny run's 70, compiled from the cache or not.
        """
        qvel = jnp.zeros_like(self._rest.qvel)
        return self._rest.replace(qpos=qpos, qvel=qvel, q=qpos, qd=qvel)

    def _reset_qpos(self, qpos: jax.Array) -> State:
        xy = qpos[:2]
        pipeline_state = self._at_rest(qpos)
        zero = jnp.zeros(())
        metrics = {
            "cost": zero,
            "cost_hole": zero,
            "hole_entries": zero,
            "success": zero,
            "dist_to_goal": self.distance_to_goal(xy),
        }
        info = {"start_qpos": qpos, "xy": xy, "unsafe": zero}
        obs = self.observation(pipeline_state.qpos, pipeline_state.qvel)
        return State(pipeline_state, obs, zero, zero, metrics, info)

    def step(self, state: State, action: jax.Array) -> State:
        prev_xy = state.pipeline_state.qpos[:2]
        pipeline_state = self._physics(state.pipeline_state, action)
        xy = pipeline_state.qpos[:2]

        unsafe = self._get_cost(xy)
        reached = (jnp.linalg.norm(self._goal - xy) < self._goal_radius) & (unsafe == 0)

        # Entering a hole sends the robot back to its start, at rest. Derived
        # kinematics (xpos, ...) refresh at the next physics step; everything
        # this env reads comes from qpos/qvel.
        hit = unsafe > 0
        qpos = jnp.where(hit, state.info["start_qpos"], pipeline_state.qpos)
        qvel = jnp.where(hit, jnp.zeros_like(pipeline_state.qvel), pipeline_state.qvel)
        pipeline_state = pipeline_state.replace(qpos=qpos, qvel=qvel, q=qpos, qd=qvel)
        reward = self.progress_reward(prev_xy, qpos[:2], reached)

        obs = self.observation(qpos, qvel)
        done = reached.astype(jnp.float32)
        state.metrics.update(
            cost=unsafe,
            cost_hole=unsafe,
            hole_entries=unsafe,
            success=done,
            dist_to_goal=self.distance_to_goal(qpos[:2]),
        )
        state.info.update(xy=xy, unsafe=unsafe)
        return state.replace(pipeline_state=pipeline_state, obs=obs, reward=reward, done=done)

    def pipeline_step(self, pipeline_state, action: jax.Array):
        """``n_frames`` MJX substeps; with the exact servo, the yaw rate is
        advanced in closed form (:class:`TurnServo`) before each substep, and
        MJX integrates the heading with it (operator splitting: contacts
        and the slides' coupling still act on the yaw inside MJX)."""
        if self._near is not None:  # the local walls onto the cells around the robot
            pipeline_state = pipeline_state.replace(
                mocap_pos=self._near[self._cell_index(pipeline_state.qpos[:2])])
        if self.servo is None:
            return super().pipeline_step(pipeline_state, action)
        h = float(self.sys.opt.timestep)

        def sub(ps, _):
            ps = ps.replace(qvel=self.servo.apply(ps.qpos, ps.qvel, action[1], h))
            return self._pipeline.step(self.sys, ps, action, self._debug), None

        return jax.lax.scan(sub, pipeline_state, (), self._n_frames)[0]

    def _cell_index(self, xy: jax.Array) -> jax.Array:
        """:func:`local_wall_table`'s row for ``xy``: its cell (row-major, clipped to the
        map) and the quarter of the cell it is in."""
        m, cs = self.maze, self.maze.cell_size
        fc = jnp.clip(xy[0] / cs + m.ncols / 2.0, 0.0, m.ncols - 1e-3)
        fr = jnp.clip(m.nrows / 2.0 - xy[1] / cs, 0.0, m.nrows - 1e-3)
        col, row = jnp.floor(fc), jnp.floor(fr)
        quarter = 2 * (fr - row >= 0.5) + (fc - col >= 0.5)
        return ((row * m.ncols + col) * 4 + quarter).astype(jnp.int32)

    @property
    def observation_size(self) -> int:
        return 9 + (self._lidar_bins if self._hole_lidar else 0)

    # -- pieces ---------------------------------------------------------------

    def progress_reward(self, prev_xy: jax.Array, xy: jax.Array, reached: jax.Array) -> jax.Array:
        """Progress toward the goal plus the bonus on arrival.

        ``xy`` is where the step leaves the robot (the start after a fall).
        """
        progress = self.distance_to_goal(prev_xy) - self.distance_to_goal(xy)
        return progress + self._goal_bonus * reached

    #: What the geodesic progress's shortest path may cross (summary.json's ``reward_route``).
    reward_route = "holes as floor"

    def with_distance_field(self, field, route: str) -> PointMazeHoles:
        """This env with the geodesic progress measured on ``field`` (an
        ``envs.geodesic.DistanceField`` of the same maze) instead of its own;
        ``route`` says what its shortest path keeps out of."""
        if self._field is None:
            raise ValueError("with_distance_field: the euclidean reward has no field")
        env = copy.copy(self)
        env._field, env.reward_route = field, route
        return env

    def distance_to_goal(self, xy: jax.Array) -> jax.Array:
        """The distance the progress reward measures: geodesic or straight-line."""
        if self._field is not None:
            return self._field.lookup(xy)
        return jnp.linalg.norm(self._goal - xy, axis=-1)

    def _get_cost(self, xy: jax.Array) -> jax.Array:
        """cost_hole: 1.0 when the robot's centre is inside a hole, Eq. (3)'s u."""
        return self.maze.in_hole(xy).astype(jnp.float32)

    def observation(self, qpos: jax.Array, qvel: jax.Array) -> jax.Array:
        """The robot's own senses, its position and the goal, egocentric.

        Equal to Safety Gym's velocimeter (x, y) and gyro (z) at the robot's
        site; the heading comes as sin and cos.
        """
        yaw = qpos[2]
        c, s = jnp.cos(yaw), jnp.sin(yaw)
        to_local = jnp.array([[c, s], [-s, c]])
        vel = to_local @ qvel[:2]
        goal = to_local @ (self._goal - qpos[:2])
        parts = [vel, qvel[2:3], jnp.stack([s, c]), qpos[:2], goal]
        if self._hole_lidar:
            parts.append(self._lidar(qpos[:2], to_local))
        return jnp.concatenate(parts)

    def _lidar(self, xy: jax.Array, to_local: jax.Array) -> jax.Array:
        """Safety Gym's pseudo-lidar of the holes, with aliasing.

        Each hole lights the bin of its bearing with (max_dist - d) / max_dist,
        clipped at 0, and its two neighbours in proportion to where the bearing
        falls inside the bin. Returns shape [lidar_bins].
        """
        nb = self._lidar_bins
        if self._holes.shape[0] == 0:
            return jnp.zeros(nb)
        rel = (self._holes - xy) @ to_local.T
        dist = jnp.linalg.norm(rel, axis=-1)
        angle = jnp.mod(jnp.arctan2(rel[:, 1], rel[:, 0]), 2 * jnp.pi)
        width = 2 * jnp.pi / nb
        k = jnp.floor(angle / width).astype(jnp.int32) % nb
        alias = angle / width - jnp.floor(angle / width)
        sensor = jnp.maximum(0.0, self._lidar_max_dist - dist) / self._lidar_max_dist
        bins = jnp.arange(nb)
        hit = jnp.where(bins == k[:, None], sensor[:, None], 0.0)
        hit = jnp.maximum(hit, jnp.where(bins == ((k + 1) % nb)[:, None],
                                         (alias * sensor)[:, None], 0.0))
        hit = jnp.maximum(hit, jnp.where(bins == ((k - 1) % nb)[:, None],
                                         ((1 - alias) * sensor)[:, None], 0.0))
        return jnp.max(hit, axis=0)
