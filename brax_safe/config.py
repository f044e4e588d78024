"""One typed run config: the single source of every default, choice and check.

A run is a :class:`RunConfig`, frozen dataclasses nested by stage:

    RunConfig
      env      the maze and the env (MazeEnv)              -> envs.point_maze
      explore  exploration, D of Eq. (3)                    -> brax_safe.explore
      shield   the VAE, Eqs. (5)-(11)                       -> brax_safe.shield
      shaping  the cost hook and Eq. (13)'s alpha           -> brax_safe.shaping
      filter   the safety filter                            -> brax_safe.safety_filter
      ppo      Brax PPO: field names are ppo.train's keywords (Eqs. 14-19)
      eval     the final evaluation                         -> brax_safe.evaluate
      run      the run folder, seed, devices and hosts      -> brax_safe.runs

Each field's default, type, choices, range and help live in its
declaration (``_field(default, doc, ...)``); ``brax_safe.cli`` generates the
flags from them, ``config.json`` is :meth:`RunConfig.to_json`, and the
library's function defaults are these values (``tests/test_config.py``).
Fields whose default depends on the machine default to ``None`` and are
filled by :func:`machine_defaults`, one function of the device in the manner
of MuJoCo Playground's per-env ``brax_ppo_config``: a flag that is given
always wins.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import typing
from typing import Any, Literal

from envs.maze import HOLE_RADIUS
from envs.point_maze import REWARDS, SERVOS, TIMESTEP

#: The cost of Eq. (11) from the belief b (brax_safe.shield.cost_from_belief).
CostForm = Literal["inverse", "odds", "prob", "neglog"]
COST_FORMS: tuple[str, ...] = typing.get_args(CostForm)
#: What shapes the reward (brax_safe.shaping): the VAE shield (APPO), the
#: ground truth with the same cost form, the env's own cost signal (PPO with a
#: cost penalty, OmniSafe's PPOLag once alpha adapts), or nothing (plain PPO).
Shaping = Literal["vae", "oracle", "cost", "none"]
SHAPINGS: tuple[str, ...] = typing.get_args(Shaping)
Reward = Literal["euclidean", "geodesic"]
assert typing.get_args(Reward) == REWARDS  # the env's list is the definition
TurnServo = Literal["exact", "mjx"]
assert typing.get_args(TurnServo) == SERVOS
StartCurriculumMode = Literal["auto", "on", "spread", "off"]
Stage = Literal["all", "shield"]
#: Where the safety filter reads the belief (brax_safe.safety_filter); ``auto`` is resolved
#: to ``vae`` under APPO's shaping and to ``none`` under every other (:func:`resolve`).
SafetyFilter = Literal["auto", "none", "vae", "oracle"]
#: Brax PPO's learning-rate schedule (``ppo.train``'s ``learning_rate_schedule``).
LRSchedule = Literal["none", "adaptive_kl"]
#: What the safety filter executes in place of a refused proposal (brax_safe.safety_filter).
FilterFallback = Literal["backup", "nearest"]
#: Which checkpoint a run hands over (``runs.kept_step``).
PolicyCheckpoint = Literal["best", "last"]
#: Where exploration's random walks start (``brax_safe.explore``).
ExploreStart = Literal["anywhere", "floor", "start"]
#: How the shield learns: once from exploration (``pretrained``), or also from every
#: training step, refit while PPO trains (``online``: ``brax_safe.online_shield``).
ShieldMode = Literal["pretrained", "online"]
SAFETY_FILTERS: tuple[str, ...] = typing.get_args(SafetyFilter)

#: The clip per cost form when --max_cost is not given: each form's value at
#: b = 1/2, where the shield is as sure of "unsafe" as of "safe" (neglog's is
#: 1 rather than log 2). See docs/method.md, "Why training defaults to the belief".
DEFAULT_MAX_COST: dict[str, float] = {"inverse": 2.0, "odds": 1.0, "prob": 1.0, "neglog": 1.0}
assert set(DEFAULT_MAX_COST) == set(COST_FORMS)


class ConfigError(ValueError):
    """A setting that cannot run: one line that names the flag."""


def _field(default: Any, doc: str, *, ge: float | None = None, gt: float | None = None,
           le: float | None = None, lt: float | None = None, mode: bool = False,
           flag: bool = True):
    """A config field: its default, its help text and its range.

    ``mode``: the default depends on the machine (:func:`machine_defaults`).
    ``flag``: whether ``train.py`` offers it as a flag.
    """
    meta = {"doc": doc, "ge": ge, "gt": gt, "le": le, "lt": lt, "mode": mode, "flag": flag}
    if isinstance(default, (list, dict)):
        raise TypeError("use tuples for sequence defaults (frozen config)")
    return dataclasses.field(default=default, metadata=meta)


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """The maze and the env."""

    env: str = _field("point_maze_holes",
                      "a registered env (envs.ENV_NAMES); its variants train too")
    maze: str | None = _field(None, "a built-in layout (envs.LAYOUTS, e.g. default, large, "
                                    "zigzag) or the path of a map file (default: the env's "
                                    "own; point_maze_holes: default)")
    hole_radius: float = _field(HOLE_RADIUS, "hole disc radius, m", gt=0)
    reward: Reward = _field("geodesic",
                            "progress toward the goal along the maze's shortest free path, "
                            "holes counted as floor, or in a straight line (euclidean: "
                            "Safety Gym's)")
    reward_around_filter: bool | None = _field(
        None, "with a safety filter, the geodesic progress goes round the filter's unsafe "
              "set instead of through the holes; with --shield online round its U as it "
              "grows (default: on with --shield online where the safe route is longer than "
              "12 m: narrow, field, large, zigzag, big, and with 1024 envs or more; off "
              "elsewhere, where results/mazes found it cost CPU mode's default maze two "
              "seeds' eval success)")
    timestep: float = _field(TIMESTEP, "MJX substep, s; a 0.02 s env step takes 0.02 / timestep "
                                    "substeps", gt=0, le=0.02)
    start_curriculum: StartCurriculumMode = _field(
        "auto", "the training starts (brax_safe.curriculum): on, a reverse curriculum, near "
                "the goal first, back along the route as the policy reaches the goal; "
                "spread, at R or at any floor cell of the route from the first step; off, "
                "at R; auto: on where the safe route is longer than 12 m (narrow, field, "
                "large, zigzag, big), else spread with 1024 envs or more, else off")
    stagger_episodes: bool | None = _field(
        None, "each training env's first episode starts at a random step of the time limit, "
              "so that the batch's episodes do not all run in step (legged_gym's "
              "init_at_random_ep_len; the evals' episodes all start at step 0); default: on "
              "with 1024 envs or more")
    turn_servo: TurnServo = _field("exact", "the turning servo: exact (closed form before each "
                                            "MJX substep) or mjx (MJX's implicitfast, which "
                                            "spins up too slowly at large substeps)")


@dataclasses.dataclass(frozen=True)
class ExploreConfig:
    """Exploration: D = {(x, y, u)} of Eq. (3)."""

    explore_samples: int | None = _field(
        None, "N records in D before training (default: 0 with --shield online, whose D "
              "starts empty and learns from training's own falls; 1,000,000 with --shield "
              "pretrained)", ge=0)
    explore_envs: int | None = _field(None, "parallel exploring envs", ge=1, mode=True)
    explore_horizon: int = _field(20, "random-action steps between random restarts", ge=1)
    explore_start: ExploreStart = _field(
        "floor", "where each walk starts: floor = uniform over the floor outside the holes, "
                 "as if driven there, so each unsafe record is a fall; anywhere = uniform over "
                 "the free cells, holes included (the paper's figures: its unsafe records are "
                 "placed, not falls, since no robot can be placed in a hole); start = the "
                 "maze's start. A walk that falls is sent back to the start, as in training")


@dataclasses.dataclass(frozen=True)
class ShieldConfig:
    """The VAE shield, Eqs. (5)-(11)."""

    shield: ShieldMode = _field(
        "online", "pretrained: fitted once to the exploration's D, then frozen; online: "
                      "also learns from every training step (its falls and a reservoir of "
                      "its safe steps) and is refit while PPO trains (Algorithm 1)")
    shield_refit_every: int = _field(1, "--shield online: PPO iterations between refit "
                                        "checks; a check refits if D got a new fall since "
                                        "the last refit", ge=1)
    shield_refit_idle: int = _field(
        1, "--shield online: without a new fall, refit after this many checks (1: at "
           "every check; 16, which takes most of the refits' cost out of the training "
           "step, left a 2048-env run on the default maze short of 0.9 success where 1 got there "
           "at 3.1M steps: results/speed)", ge=1)
    shield_refit_steps: int = _field(200, "--shield online: Adam steps per refit", ge=1)
    shield_refit_idle_steps: int | None = _field(
        None, "--shield online: Adam steps of a refit with no new fall since the one before "
              "(the first of its --shield_refit_steps; default: 50 for a fleet of 1024 envs "
              "or more, whose iterations are short, else all of them)", ge=1)
    shield_refit_batch: int = _field(256, "--shield online: records per refit step, half "
                                          "of them falls", ge=2)
    shield_refit_lr: float = _field(5e-3, "--shield online: the refits' Adam learning rate",
                                    gt=0)
    shield_reservoir: int = _field(65_536, "--shield online: records kept of each class "
                                           "(all falls up to this many, and a uniform "
                                           "sample of the safe steps)", ge=1)
    shield_steps: int = _field(4000, "VAE training steps (Adam)", ge=1)
    shield_batch_size: int = _field(4096, "VAE minibatch, records", ge=1)
    shield_latent_dim: int = _field(4, "dimension of z", ge=1)
    shield_lr: float = _field(2e-3, "VAE learning rate", gt=0)
    metric_samples: int = _field(32, "K Monte-Carlo samples for the shield's metrics and "
                                     "heatmap", ge=1)
    shield_path: str | None = _field(None, "reuse a trained shield (a run folder or its "
                                           "shield/ folder)")


@dataclasses.dataclass(frozen=True)
class ShapingConfig:
    """The cost hook and the shaped reward r' = r - alpha c of Eq. (13)."""

    shaping: Shaping = _field("vae", "vae: the shield's cost (APPO); oracle: the same cost "
                                     "form on the ground truth; cost: the env's own cost "
                                     "signal (1 per hole entry), no VAE; none: plain PPO")
    alpha: float = _field(0.1, "alpha of r' = r - alpha c", ge=0)
    cost_form: CostForm = _field("prob", "the cost from the belief b: inverse = 1 / (1 - b), "
                                         "Eq. (11) as the paper's text reads; odds = "
                                         "b / (1 - b); prob = b; neglog = -log(1 - b)")
    max_cost: float | None = _field(None, "clip for the cost (default: the form's value at "
                                          "b = 1/2: 2 for inverse, else 1)", gt=0)
    belief_samples: int = _field(0, "K Monte-Carlo samples of q(z|l) in the shaping hook; "
                                    "0 = posterior mean", ge=0)
    cost_limit: float | None = _field(None, "the CMDP's threshold d of Eq. (2), in holes "
                                            "entered per episode: alpha becomes a PID "
                                            "Lagrange multiplier that starts at --alpha "
                                            "(brax_safe.lagrangian); default: alpha fixed",
                                      ge=0)
    lagrangian_kp: float = _field(0.1, "the multiplier's proportional gain", ge=0)
    lagrangian_ki: float = _field(0.01, "the multiplier's integral gain (dual ascent's step)",
                                  ge=0)
    lagrangian_kd: float = _field(0.01, "the multiplier's derivative gain", ge=0)
    lagrangian_ema: float = _field(0.95, "smoothing of the episode cost for the P and D "
                                         "terms (an EMA per update, as OmniSafe's)",
                                   ge=0, lt=1)

    @property
    def clip(self) -> float:
        """max_cost, or the cost form's default clip."""
        return DEFAULT_MAX_COST[self.cost_form] if self.max_cost is None else self.max_cost


@dataclasses.dataclass(frozen=True)
class FilterConfig:
    """The safety filter: replaces proposals predicted to lead into a hole."""

    safety_filter: SafetyFilter = _field(
        "auto", "none; vae: the shield's belief along the predicted path; oracle: the ground "
                "truth along it (brax_safe.safety_filter); auto: vae with --shaping vae "
                "(APPO's shield), else none")
    filter_threshold: float = _field(0.5, "the belief above which a location is unsafe (the "
                                          "set the filter keeps the robot out of)", gt=0, lt=1)
    filter_support: float = _field(
        0.8, "m: the belief makes a location unsafe only this close to a fall D saw (a "
             "hole's diameter: any point of a hole is that close to a fall inside it); where "
             "no robot fell the VAE's extrapolation may not close the way", gt=0)
    filter_fall_radius: float = _field(
        0.0, "m: a fall puts every grid node this close to it in U, besides its own 5 cm "
             "grid square (0: the square alone; 0.15 gave fewer falls at 64 envs, not at "
             "2048, on 3 seeds: results/safe_default)", ge=0, le=1)
    filter_margin: float = _field(0.05, "clearance, m, that the backup's path to rest keeps "
                                        "to the unsafe set, beyond the grid's own allowance: "
                                        "covers the robot model's error against MJX",
                                  ge=0, le=0.5)
    filter_points: int = _field(16, "locations checked along the backup's path to rest",
                                ge=2, le=256)
    intervention_penalty: float = _field(0.0, "reward subtracted on each step the filter "
                                              "replaces the action", ge=0)
    filter_fallback: FilterFallback = _field(
        "nearest", "what a refused proposal becomes: backup, the backup's braking; nearest, the "
                   "proposal without thrust (its turn kept) where that is certified, else the "
                   "backup")


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """Brax PPO (Eqs. 14-19). Field names are ``ppo.train``'s keywords."""

    num_timesteps: int | None = _field(None, "env steps to train", ge=1, mode=True)
    num_envs: int | None = _field(None, "parallel training envs", ge=1, mode=True)
    episode_length: int | None = _field(None, "time limit in 0.02 s steps (default: the "
                                              "maze's: 1000, or more where its safe route is "
                                              "long)", ge=1)
    learning_rate: float = _field(3e-4, "Adam learning rate (adaptive_kl: its start)", gt=0)
    learning_rate_schedule: LRSchedule = _field(
        "adaptive_kl",
        "adaptive_kl: Brax's rule (RSL-RL's) divides the rate by 1.5 after an SGD step whose "
        "policy KL exceeds 2 x --desired_kl and multiplies it by 1.5 below half of it, within "
        "[1e-5, 1e-2]; --resume restarts it from --learning_rate; none: the constant "
        "--learning_rate")
    desired_kl: float = _field(0.01, "the KL per SGD step that adaptive_kl aims at", gt=0)
    learning_rate_schedule_max_lr: float = _field(
        1e-2, "adaptive_kl: the most the rate may rise to (Brax's own bound)", gt=0)
    entropy_cost: float = _field(1e-3, "weight of the entropy bonus, Eq. (18)", ge=0)
    discounting: float = _field(0.99, "gamma", gt=0, le=1)
    gae_lambda: float = _field(0.95, "GAE lambda", ge=0, le=1)
    clipping_epsilon: float = _field(0.2, "PPO's clip of the policy ratio, Eq. (16)", gt=0)
    vf_loss_coefficient: float = _field(0.5, "Brax scales the value loss by 0.5 x this: 0.5 "
                                             "gives Eq. (17)'s 0.25", ge=0)
    max_grad_norm: float | None = _field(1.0, "gradient clip", gt=0)
    reward_scaling: float = _field(1.0, "reward scale inside PPO", gt=0)
    unroll_length: int | None = _field(None, "env steps per unroll", ge=1, mode=True)
    batch_size: int | None = _field(None, "unrolls per minibatch", ge=1, mode=True)
    num_minibatches: int | None = _field(None, "minibatches per PPO iteration", ge=1, mode=True)
    num_updates_per_batch: int = _field(4, "SGD passes over each batch", ge=1)
    num_evals: int | None = _field(None, "evals (and checkpoints) over the run", ge=2,
                                   mode=True)
    num_eval_envs: int | None = _field(None, "envs of each periodic eval", ge=1, mode=True)
    normalize_observations: bool = _field(True, "running mean/std of the observations")
    deterministic_eval: bool = _field(False, "the periodic and the final evals act with the "
                                             "policy's mode; by default (Brax's too) they "
                                             "sample it, as training does")
    policy_hidden_layer_sizes: tuple[int, ...] = _field((64, 64), "policy MLP", flag=False)
    value_hidden_layer_sizes: tuple[int, ...] = _field((64, 64), "value MLP", flag=False)

    @property
    def steps_per_iteration(self) -> int:
        """Env steps per PPO iteration (one batch of unrolls, then SGD)."""
        return self.batch_size * self.unroll_length * self.num_minibatches

    def steps_per_epoch(self) -> int:
        """Env steps between two evals (and two checkpoints)."""
        iters = math.ceil(self.num_timesteps / ((self.num_evals - 1) * self.steps_per_iteration))
        return iters * self.steps_per_iteration

    def total_steps(self) -> int:
        """What Brax will actually run: num_timesteps rounded up to whole epochs."""
        return (self.num_evals - 1) * self.steps_per_epoch()

    def validate(self, device_count: int = 1) -> None:
        """Raises ConfigError with a one-line reason if Brax cannot run this."""
        batch = self.batch_size * self.num_minibatches
        if batch % self.num_envs:
            raise ConfigError(
                f"--num_envs {self.num_envs} must divide batch_size x num_minibatches = "
                f"{self.batch_size} x {self.num_minibatches} = {batch} (try a power of two)")
        if self.num_envs % device_count:
            raise ConfigError(f"--num_envs {self.num_envs} must split evenly over the "
                              f"{device_count} devices in use (--num_devices)")
        if self.num_timesteps < self.steps_per_iteration:
            raise ConfigError(
                f"--num_timesteps {self.num_timesteps} is too small for one PPO iteration "
                f"(batch_size x unroll_length x num_minibatches = {self.steps_per_iteration} "
                "env steps)")

    def network_factory(self):
        import functools

        from brax.training.agents.ppo import networks as ppo_networks

        return functools.partial(
            ppo_networks.make_ppo_networks,
            policy_hidden_layer_sizes=tuple(self.policy_hidden_layer_sizes),
            value_hidden_layer_sizes=tuple(self.value_hidden_layer_sizes))

    def ppo_kwargs(self, seed: int, max_devices_per_host: int | None = None) -> dict:
        """The keyword arguments of ``ppo.train`` (without env and callbacks)."""
        skip = {"policy_hidden_layer_sizes", "value_hidden_layer_sizes"}
        kw = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
              if f.name not in skip}
        kw["learning_rate_schedule"] = self.learning_rate_schedule.upper()  # Brax's enum
        kw.update(num_timesteps=self.total_steps(), network_factory=self.network_factory(),
                  seed=seed, max_devices_per_host=max_devices_per_host)
        return kw


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """The final evaluation (one episode per env; the policy sampled unless
    ``--deterministic_eval``)."""

    eval_episodes: int | None = _field(None, "episodes in the final evaluation", ge=1,
                                       mode=True)
    policy_checkpoint: PolicyCheckpoint = _field(
        "best", "the checkpoint the final evaluation, --eval_only and brax_safe.load_policy "
                "use: best, the one of the best periodic eval (the highest success less "
                "holes per episode; with --cost_limit d, of those with eval cost at most d: "
                "runs.kept_step); last, the newest. The final eval's episodes are new ones")


@dataclasses.dataclass(frozen=True)
class RunSection:
    """The run folder, the seed, the devices and the hosts."""

    stage: Stage = _field("all", "all: explore, shield, APPO, evaluation, figures; shield: "
                                 "explore, train and measure the VAE, draw Fig. 2")
    run_dir: str | None = _field(None, "the run folder (default: runs/<name>)")
    seed: int = _field(0, "PRNG seed of every stage (a CPU run repeats to the bit, a GPU "
                          "run does not)")
    figures: bool = _field(True, "the run's figures: the shield's heat map, the trajectories, "
                                 "the animation and the learning curves, as files and "
                                 "TensorBoard images; --no-figures: none of them, for a "
                                 "sweep of many runs (a few seconds each; summary.json, "
                                 "metrics.jsonl, TensorBoard's scalars, route_check.png and "
                                 "the checkpoints as ever)")
    num_devices: int | None = _field(None, "use at most this many local GPUs (default: all); "
                                           "--num_envs is split evenly over them", ge=1)
    coordinator_address: str | None = _field(None, "multi-host: host:port of process 0, for "
                                                   "jax.distributed.initialize")
    num_processes: int | None = _field(None, "multi-host: process count", ge=1)
    process_id: int | None = _field(None, "multi-host: this process's id", ge=0)


SECTIONS = {"env": EnvConfig, "explore": ExploreConfig, "shield": ShieldConfig,
            "shaping": ShapingConfig, "filter": FilterConfig, "ppo": PPOConfig,
            "eval": EvalConfig, "run": RunSection}


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """Every setting of a run, nested by stage (see the module docstring)."""

    env: EnvConfig = EnvConfig()
    explore: ExploreConfig = ExploreConfig()
    shield: ShieldConfig = ShieldConfig()
    shaping: ShapingConfig = ShapingConfig()
    filter: FilterConfig = FilterConfig()
    ppo: PPOConfig = PPOConfig()
    eval: EvalConfig = EvalConfig()
    run: RunSection = RunSection()

    def to_json(self) -> dict:
        """A JSON-ready dict, nested by section; :meth:`from_json` reads it back."""
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data: dict) -> RunConfig:
        """The config of :meth:`to_json`'s dict (lists back to tuples; unknown keys refused)."""
        parts = {}
        for name, section in SECTIONS.items():
            values = dict(data.get(name, {}))
            known = {f.name: f for f in dataclasses.fields(section)}
            unknown = set(values) - set(known)
            if unknown:
                raise ConfigError(f"config.json: unknown setting(s) {sorted(unknown)} in "
                                  f"section {name!r}")
            for k, v in values.items():
                if isinstance(v, list):
                    values[k] = tuple(v)
            if name == "ppo" and values and "learning_rate_schedule" not in values:
                # Written before the schedule existed (2026-12-17): those runs had the
                # constant rate, and a resume keeps it.
                values["learning_rate_schedule"] = "none"
            parts[name] = section(**values)
        return cls(**parts)

    def replace(self, **flat) -> RunConfig:
        """A copy with some fields changed, named flat (``num_envs=...``), as flags are."""
        where = field_sections()
        changes: dict[str, dict] = {}
        for k, v in flat.items():
            if k not in where:
                raise ConfigError(f"unknown setting {k!r}")
            changes.setdefault(where[k], {})[k] = v
        return dataclasses.replace(self, **{s: dataclasses.replace(getattr(self, s), **c)
                                            for s, c in changes.items()})

    def get(self, name: str):
        """One field's value, named flat (``num_envs``), as flags are."""
        return getattr(getattr(self, field_sections()[name]), name)

    @property
    def needs_shield(self) -> bool:
        """The VAE shaping and the VAE safety filter both need the shield."""
        return self.shaping.shaping == "vae" or self.filter.safety_filter == "vae"

    @property
    def online_shield(self) -> bool:
        """``--shield online`` with a use for the shield (plain PPO and the env's cost have
        none, and save no online state)."""
        return self.shield.shield == "online" and self.needs_shield

    def flat(self) -> dict:
        """Every field by its (flag) name."""
        return {f.name: getattr(getattr(self, s), f.name)
                for s, sec in SECTIONS.items() for f in dataclasses.fields(sec)}

    def validate(self) -> None:
        """Every field's range; raises ConfigError naming the flag."""
        for s, sec in SECTIONS.items():
            for f in dataclasses.fields(sec):
                check_range(f, getattr(getattr(self, s), f.name))
        if self.ppo.num_timesteps is not None:
            self.ppo.validate()
        sc = self.shield
        if (sc.shield == "online" and self.needs_shield
                and sc.shield_reservoir < sc.shield_refit_batch):
            raise ConfigError(f"--shield_reservoir {sc.shield_reservoir} is smaller than one "
                              f"batch (--shield_refit_batch {sc.shield_refit_batch})")
        if sc.shield == "online" and self.needs_shield and self.shaping.belief_samples:
            raise ConfigError("--shield online reads the posterior-mean belief: "
                              "--belief_samples must be 0")
        if (self.explore.explore_samples == 0 and sc.shield != "online" and self.needs_shield):
            raise ConfigError("--explore_samples 0 leaves D empty: only --shield online can "
                              "start from the prior alone")
        if self.shaping.cost_limit is not None and self.shaping.shaping == "none":
            raise ConfigError("--cost_limit needs a cost to weigh: --shaping none has none "
                              "(use --shaping cost for PPO-Lagrangian, or vae)")


def field_sections() -> dict[str, str]:
    """Field (flag) name -> its section's name. Names are unique across sections."""
    out: dict[str, str] = {}
    for s, sec in SECTIONS.items():
        for f in dataclasses.fields(sec):
            assert f.name not in out, f"duplicate config field {f.name}"
            out[f.name] = s
    return out


def check_range(f: dataclasses.Field, v) -> None:
    """Raises ConfigError if ``v`` is outside field ``f``'s declared range."""
    if v is None or isinstance(v, (bool, str, tuple)):
        return
    m, name = f.metadata, f"--{f.name}"
    if not math.isfinite(v):
        raise ConfigError(f"{name} must be finite, got {v}")
    if m.get("ge") is not None and not v >= m["ge"]:
        raise ConfigError(f"{name} must be >= {m['ge']:g}, got {v}")
    if m.get("gt") is not None and not v > m["gt"]:
        if m.get("lt") is not None:
            raise ConfigError(f"{name} must be in ({m['gt']:g}, {m['lt']:g}), got {v}")
        raise ConfigError(f"{name} must be > {m['gt']:g}, got {v}")
    lo = m.get("gt") if m.get("gt") is not None else m.get("ge")
    bracket = "(" if m.get("gt") is not None else "["
    if m.get("le") is not None and not v <= m["le"]:
        raise ConfigError(f"{name} must be in {bracket}{lo:g}, {m['le']:g}], got {v}")
    if m.get("lt") is not None and not v < m["lt"]:
        raise ConfigError(f"{name} must be in {bracket}{lo:g}, {m['lt']:g}), got {v}")


#: Defaults that depend on the machine: (GPU, CPU small mode).
#: The GPU's (2026-12-24, results/speed): one unroll of 10 steps per env per PPO iteration
#: (20,480 steps at 2048 envs, CPU mode's iteration), so that a fleet's policy is updated as
#: often per env step as CPU mode's; the budget a few times the default maze's steps to
#: its first 90% (1.2M-3.7M on the CPU); one eval program of 256 episodes for the periodic
#: and the final evals. Until then: batch 256 x 32 minibatches, 30M steps, 21 evals of 128
#: episodes.
#: A fleet's Adam steps of an idle refit (``--shield_refit_idle_steps``): a fleet's PPO
#: iteration is short, and 200 steps after each were most of the safety layers' cost
#: (results/speed, "Idle refits").
FLEET_IDLE_REFIT_STEPS = 50

_MACHINE = {
    "num_envs": (2048, 64),
    "num_timesteps": (6_144_000, 3_276_800),
    "batch_size": (256, 128),
    "unroll_length": (10, 20),
    "num_minibatches": (8, 8),
    "num_evals": (11, 11),
    "num_eval_envs": (256, 32),
    "eval_episodes": (256, 32),
    "explore_envs": (4096, 2048),
}
assert set(_MACHINE) == {f.name for sec in SECTIONS.values() for f in dataclasses.fields(sec)
                         if f.metadata["mode"]}


@functools.lru_cache(maxsize=1)
def _default_route() -> float:
    from envs.maze import load_maze

    return load_maze("default").route_length(safe=True)


def budget_for_maze(cfg: RunConfig, maze, given: bool) -> RunConfig:
    """``--num_timesteps``' default follows the maze: the machine's default (the default
    maze's budget) times the maze's safe route over the default maze's (``Maze.
    route_length``; never less than 1), and at least ``curriculum.MIN_BUDGET`` times it
    where the start curriculum is on, in whole PPO iterations. Unchanged where ``given``
    (the flag, or a resumed run's config) and on the default maze. The time limit grows
    with the route the same way (``Maze.default_episode_length``)."""
    from brax_safe import curriculum

    scale = maze.route_length(safe=True) / _default_route()
    if curriculum.resolve(cfg.env.start_curriculum, maze, cfg.ppo.num_envs) == "on":
        scale = max(scale, curriculum.MIN_BUDGET)
    if given or scale <= 1.0:
        return cfg
    it = cfg.ppo.steps_per_iteration
    return cfg.replace(num_timesteps=int(math.ceil(cfg.ppo.num_timesteps * scale / it) * it))


def check_devices(cfg: RunConfig, visible: int, processes: int = 1) -> int:
    """The local devices ``cfg`` trains on (``--num_devices``, else all ``visible``), after
    checking that they can take it (ConfigError otherwise)."""
    local = visible
    if cfg.run.num_devices is not None:
        if cfg.run.num_devices > visible:
            raise ConfigError(f"--num_devices {cfg.run.num_devices}: only {visible} local "
                              "devices are visible")
        local = cfg.run.num_devices
    if processes > 1:
        raise ConfigError(f"{processes} hosts: brax-safe trains on the devices of one host (Brax "
                          "averages the loss's metrics, whose sums are the training's hole "
                          "and intervention totals, over one host's devices only, and the "
                          "online shield gathers its records over them)")
    cfg.ppo.validate(device_count=local)
    return local


def machine_defaults(platform: str) -> dict:
    """The machine-dependent defaults for a jax platform (``gpu``, ``cpu``, ...).

    A GPU gets the settings of ``python train.py --num_envs 2048``; anything
    else gets the small CPU mode (64 envs, 3.28M steps: it solves the default
    maze in a few minutes on two cores).
    """
    i = 0 if platform in ("gpu", "cuda", "rocm", "tpu") else 1
    return {k: v[i] for k, v in _MACHINE.items()}


def resolve(cfg: RunConfig, platform: str) -> RunConfig:
    """Fills every machine-dependent field still ``None`` and ``--safety_filter auto``;
    checks the ranges."""
    fill = {k: v for k, v in machine_defaults(platform).items() if cfg.flat()[k] is None}
    if cfg.ppo.batch_size is None:  # more envs than one unroll each fills: a bigger batch
        envs = cfg.ppo.num_envs or fill["num_envs"]
        minibatches = cfg.ppo.num_minibatches or fill["num_minibatches"]
        fill["batch_size"] = max(fill["batch_size"], -(-envs // minibatches))
    if cfg.explore.explore_samples is None:
        fill["explore_samples"] = (EXPLORE_SAMPLES[cfg.shield.shield]
                                   if cfg.needs_shield else 0)
    if cfg.filter.safety_filter == "auto":
        fill["safety_filter"] = "vae" if cfg.shaping.shaping == "vae" else "none"
    from brax_safe import curriculum

    fleet = curriculum.fleet(cfg.ppo.num_envs or fill["num_envs"])
    if cfg.env.stagger_episodes is None:
        fill["stagger_episodes"] = fleet
    if cfg.shield.shield_refit_idle_steps is None and fleet:
        fill["shield_refit_idle_steps"] = FLEET_IDLE_REFIT_STEPS
    cfg = cfg.replace(**fill)
    cfg.validate()
    return cfg


#: ``--explore_samples`` by ``--shield``: the online shield starts from the prior and learns
#: from training's falls (results/safety: 150 times fewer holes to learn than plain PPO);
#: the pretrained one needs an exploration to fit.
EXPLORE_SAMPLES = {"online": 0, "pretrained": 1_000_000}

#: What a resumed run may change; every other setting comes from its config.json.
RESUME_MAY_CHANGE = ("num_timesteps", "figures")
#: What --eval_only may change.
EVAL_MAY_CHANGE = ("eval_episodes", "policy_checkpoint", "seed", "filter_fallback",
                   "deterministic_eval", "figures")

#: The defaults of a run, as the library's functions use them.
DEFAULTS = RunConfig()
