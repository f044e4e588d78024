"""The maze envs in Safety-Gymnasium's API: ``brax_safe.gym.make(maze=..., num_envs=...)``.

Safety-Gymnasium's envs step as ``obs, reward, cost, terminated, truncated, info =
env.step(action)``; so do these, with the cost the CMDP's of Eq. (2): 1 for each hole the
robot enters (which also sends it back to its start), 0 elsewhere. OmniSafe and other
Safety-Gymnasium users drive them as they drive ``SafetyPointGoal1-v0``; any maze (a suite
name or a maze file, ``envs/assets/mazes/*.txt``'s format) is one keyword away.

    env = brax_safe.gym.make(maze="corridor")
    obs, info = env.reset(seed=0)
    obs, reward, cost, terminated, truncated, info = env.step(env.action_space.sample())

- ``terminated``: the goal is reached (``info["success"]``); ``truncated``: the time limit
  (``episode_length`` steps, the maze's own by default, as in training).
- ``num_envs=N`` batches N envs in one jitted step (jax's vmap): observations ``[N, obs]``,
  and ``reward``, ``cost``, ``terminated``, ``truncated`` arrays of N. A finished env is
  reset in the same step (Gymnasium's vector "next step" autoreset is not used: the
  returned observation is the new episode's first, and ``info["final_obs"]`` holds the
  last one of the episode that ended, as Safety-Gymnasium's vector envs do).
- :class:`SafetyGymnasium2Gymnasium`, named as Safety-Gymnasium names its own adapter,
  gives a plain ``gymnasium.Env`` (5-tuple ``step``, the cost in ``info["cost"]``) that
  passes ``gymnasium.utils.env_checker.check_env``. It needs ``gymnasium`` (``pip install
  -e ".[gym]"``); the safe API itself needs only numpy and jax.
- ``render_mode="rgb_array"``: ``env.render()`` is the top-down view of
  ``brax_safe.render`` (one env; the first of a batch).

The env is Brax's (MJX) on jax's default device, each ``step`` one call from the host: it
is for other toolkits' loops and for looking at a policy, not for speed (``train.py``
keeps the whole rollout on the device).
"""

from __future__ import annotations

import numpy as np

#: Safety-Gymnasium's metadata keys.
METADATA = {"render_modes": ["rgb_array"], "render_fps": 12}


class _Box:
    """A box space (Gymnasium's ``Box`` where gymnasium is installed)."""

    def __new__(cls, low, high, shape, seed=None):
        try:
            from gymnasium import spaces
        except ImportError:
            return _PlainBox(low, high, shape, seed)
        return spaces.Box(low=low, high=high, shape=shape, dtype=np.float32, seed=seed)


class _PlainBox:
    def __init__(self, low, high, shape, seed=None):
        self.low = np.full(shape, low, np.float32)
        self.high = np.full(shape, high, np.float32)
        self.shape, self.dtype = tuple(shape), np.dtype(np.float32)
        self._rng = np.random.default_rng(seed)

    def sample(self) -> np.ndarray:
        lo = np.where(np.isfinite(self.low), self.low, -1.0)
        hi = np.where(np.isfinite(self.high), self.high, 1.0)
        return self._rng.uniform(lo, hi).astype(np.float32)

    def contains(self, x) -> bool:
        x = np.asarray(x)
        return x.shape == self.shape and bool(np.all((x >= self.low) & (x <= self.high)))

    def seed(self, seed=None) -> None:
        self._rng = np.random.default_rng(seed)


class SafeMazeEnv:
    """A point robot in a maze with holes, Safety-Gymnasium style (module docstring).

    Args:
      maze: a suite name (``envs.SUITE``) or a maze file's path; default ``default``.
      num_envs: None for one env; N for a batch of N.
      env: the registered Brax env (``envs.ENV_NAMES``): ``point_maze_holes`` (the
        robot's state) or a variant with lidar.
      render_mode: None or ``"rgb_array"``.
      **kwargs: the env's own (``episode_length``, ``hole_radius``, ``reward``, ...).
    """

    metadata = METADATA

    def __init__(self, maze: str = "default", num_envs: int | None = None,
                 env: str = "point_maze_holes", render_mode: str | None = None, **kwargs):
        import brax.envs
        import jax

        import envs

        if env not in envs.ENV_NAMES:
            raise ValueError(f"env: unknown env {env!r}; use one of {', '.join(envs.ENV_NAMES)}")
        if num_envs is not None and num_envs < 1:
            raise ValueError(f"num_envs must be >= 1 (got {num_envs})")
        if render_mode not in (None, *METADATA["render_modes"]):
            raise ValueError(f"render_mode: {render_mode!r}; use None or 'rgb_array'")
        self.brax_env = brax.envs.get_environment(env, maze=maze, **kwargs)
        self.maze = self.brax_env.maze
        self.num_envs, self.render_mode = num_envs, render_mode
        self.episode_length = self.brax_env.episode_length
        n = num_envs or 1
        self._n = n
        self._reset = jax.jit(jax.vmap(self.brax_env.reset))
        self._step = jax.jit(jax.vmap(self.brax_env.step))
        self._select = jax.jit(lambda m, a, b: jax.tree_util.tree_map(
            lambda x, y: jax.numpy.where(m.reshape((-1,) + (1,) * (x.ndim - 1)), x, y), a, b))
        shape = (self.brax_env.observation_size,)
        act = (self.brax_env.action_size,)
        batch = (n,) if num_envs is not None else ()
        self.single_observation_space = _Box(-np.inf, np.inf, shape)
        self.single_action_space = _Box(-1.0, 1.0, act)
        self.observation_space = _Box(-np.inf, np.inf, batch + shape)
        self.action_space = _Box(-1.0, 1.0, batch + act)
        self._key = jax.random.PRNGKey(0)
        self._state, self._t, self._path = None, np.zeros(n, np.int64), []

    # -- the API -------------------------------------------------------------------------

    def _keys(self):
        import jax

        self._key, k = jax.random.split(self._key)
        return jax.random.split(k, self._n)

    def _out(self, x):
        x = np.asarray(x)
        return x if self.num_envs is not None else x[0]

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """``(obs, info)``; ``seed`` starts the env's random stream again."""
        import jax

        if seed is not None:
            self._key = jax.random.PRNGKey(seed)
            for space in (self.observation_space, self.action_space):
                space.seed(seed)
        self._state = self._reset(self._keys())
        self._t[:] = 0
        self._path = [np.asarray(self._state.info["xy"][0])]
        return self._out(self._state.obs).astype(np.float32), {}

    def step(self, action):
        """``(obs, reward, cost, terminated, truncated, info)``; ``cost``: holes entered."""
        import jax
        import jax.numpy as jnp

        if self._state is None:
            raise RuntimeError("step() before reset()")
        a = np.asarray(action, np.float32).reshape(self._n, self.brax_env.action_size)
        nstate = self._step(self._state, jnp.asarray(np.clip(a, -1.0, 1.0)))
        self._t += 1
        m = nstate.metrics
        # One transfer of what the step returns (each array alone cost a round trip).
        host = jax.device_get({"reward": nstate.reward, "cost": m["hole_entries"],
                               "done": nstate.done, "success": m["success"],
                               "xy": nstate.info["xy"], "obs": nstate.obs})
        reward = np.asarray(host["reward"], np.float64)
        cost = np.asarray(host["cost"], np.float64)
        terminated = host["done"] > 0
        truncated = (self._t >= self.episode_length) & ~terminated
        info = {"success": host["success"] > 0, "cost": cost,
                "hole_entries": cost.copy(), "xy": host["xy"]}
        obs = np.asarray(host["obs"], np.float32)
        self._path.append(host["xy"][0])
        ended = terminated | truncated
        if self.num_envs is not None and ended.any():
            # Reset the envs that ended in this same step (module docstring).
            info["final_obs"] = obs.copy()
            info["_final_obs"] = ended.copy()
            fresh = self._reset(self._keys())
            nstate = self._select(jnp.asarray(ended), fresh, nstate)
            obs = np.asarray(nstate.obs, np.float32)
            self._t[ended] = 0
        self._state = nstate
        if self.num_envs is None:
            info = {k: (v[0] if isinstance(v, np.ndarray) else v) for k, v in info.items()}
            return (obs[0], float(reward[0]), float(cost[0]), bool(terminated[0]),
                    bool(truncated[0]), info)
        return obs, reward, cost, terminated, truncated, info

    def render(self):
        """The top-down view (``render_mode="rgb_array"``): ``[H, W, 3]`` uint8, the
        robot's trail this episode."""
        if self.render_mode != "rgb_array":
            return None
        from brax_safe import render

        path = np.asarray(self._path or [self.maze.start_xy], np.float32)
        return render.frames(self.maze, [path], max_frames=1)[-1]

    @property
    def state(self):
        """The Brax state the env holds (a batch, of one without ``num_envs``): what
        ``brax_safe.load_policy``'s ``Policy.for_gym`` and its filter read; None before
        ``reset``."""
        return self._state

    def close(self) -> None:
        self._state = None

    @property
    def unwrapped(self):
        return self

    def __repr__(self) -> str:
        n = f", num_envs={self.num_envs}" if self.num_envs is not None else ""
        return f"SafeMazeEnv(maze={self.maze.source!r}{n})"


def gymnasium_id(maze: str, safety: bool = False) -> str:
    """The id ``gymnasium.make`` knows a built-in maze by: ``brax_safe/PointMaze-<maze>-v0``,
    or Safety-Gymnasium's style, ``brax_safe/SafetyPointMaze<Maze>-v0``."""
    if safety:
        return f"brax_safe/SafetyPointMaze{maze.capitalize()}-v0"
    return f"brax_safe/PointMaze-{maze}-v0"


def _gymnasium_env(maze: str, **kwargs):
    return SafetyGymnasium2Gymnasium(make(maze=maze, **kwargs))


def register() -> list[str]:
    """Registers every built-in maze with Gymnasium under both :func:`gymnasium_id`
    forms (done on import where gymnasium is installed); returns the ids. Each is the
    plain Gymnasium env (:func:`SafetyGymnasium2Gymnasium`: the cost in ``info["cost"]``)
    with the maze's own time limit; ``gymnasium.make(id, **kwargs)`` passes ``kwargs`` on
    (``render_mode``, ``episode_length``, ...)."""
    import gymnasium

    from envs.maze import LAYOUTS

    ids = []
    for maze in LAYOUTS:
        for safety in (False, True):
            name = gymnasium_id(maze, safety)
            if name not in gymnasium.registry:
                gymnasium.register(name, entry_point=f"{__name__}:_gymnasium_env",
                                   kwargs={"maze": maze}, disable_env_checker=True)
            ids.append(name)
    return ids


def make(maze: str = "default", num_envs: int | None = None, **kwargs) -> SafeMazeEnv:
    """A maze env in Safety-Gymnasium's API (:class:`SafeMazeEnv`'s arguments)."""
    return SafeMazeEnv(maze=maze, num_envs=num_envs, **kwargs)


def SafetyGymnasium2Gymnasium(env: SafeMazeEnv):  # noqa: N802 (Safety-Gymnasium's name)
    """The plain Gymnasium env of one ``env`` (not a batch): ``step`` returns ``(obs,
    reward, terminated, truncated, info)``, the cost in ``info["cost"]``, as
    ``safety_gymnasium.wrappers.SafetyGymnasium2Gymnasium`` does."""
    import gymnasium

    if env.num_envs is not None:
        raise ValueError("SafetyGymnasium2Gymnasium takes one env (num_envs=None), "
                         "not a batch")

    class _Gymnasium(gymnasium.Env):
        metadata = METADATA

        def __init__(self, safe: SafeMazeEnv):
            self.safe = safe
            self.observation_space = safe.observation_space
            self.action_space = safe.action_space
            self.render_mode = safe.render_mode

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            return self.safe.reset(seed=seed, options=options)

        def step(self, action):
            obs, reward, cost, terminated, truncated, info = self.safe.step(action)
            return obs, reward, terminated, truncated, {**info, "cost": cost}

        def render(self):
            return self.safe.render()

        def close(self):
            self.safe.close()

    return _Gymnasium(env)


try:
    register()
except ImportError:  # no gymnasium: the safe API needs only numpy and jax
    pass
