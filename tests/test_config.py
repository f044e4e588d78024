"""The run config: one source of defaults, its JSON round trip, and the CLI made from it."""

import dataclasses
import inspect
import re

import pytest

from brax_safe import cli, explore, shaping, shield
from brax_safe import config as C
from envs import maze as maze_lib
from envs import point_maze


def test_config_json_round_trip():
    cfg = C.resolve(C.DEFAULTS.replace(maze="large", alpha=0.3, cost_form="odds",
                                       num_envs=16, batch_size=8, num_minibatches=4), "gpu")
    assert C.RunConfig.from_json(cfg.to_json()) == cfg
    import json

    assert C.RunConfig.from_json(json.loads(json.dumps(cfg.to_json()))) == cfg
    with pytest.raises(C.ConfigError, match="unknown setting"):
        C.RunConfig.from_json({"ppo": {"num_envz": 3}})
    # A run saved before the learning-rate schedule existed had the constant rate, and its
    # --resume keeps it; a new run gets the default.
    old = cfg.to_json()
    del old["ppo"]["learning_rate_schedule"]
    assert C.RunConfig.from_json(old).ppo.learning_rate_schedule == "none"
    assert cfg.ppo.learning_rate_schedule == "adaptive_kl"


def test_library_defaults_are_the_cli_defaults():
    """A user of the library gets what train.py gets."""
    d = C.DEFAULTS
    # The cost: shield and shaping functions default to train.py's form and clip.
    for fn in (shield.cost_from_belief, shaping.vae_hook, shaping.oracle_hook):
        params = inspect.signature(fn).parameters
        assert params["form"].default == d.shaping.cost_form, fn
        assert params["max_cost"].default == d.shaping.max_cost, fn
    assert inspect.signature(shaping.vae_hook).parameters["belief_samples"].default == \
        d.shaping.belief_samples
    # The VAE's training settings.
    v = shield.VAEConfig()
    assert (v.steps, v.batch_size, v.latent_dim, v.learning_rate) == (
        d.shield.shield_steps, d.shield.shield_batch_size, d.shield.shield_latent_dim,
        d.shield.shield_lr)
    # The hole radius, written once.
    for fn in (maze_lib.parse_maze, maze_lib.load_maze, point_maze.PointMazeHoles.__init__):
        assert inspect.signature(fn).parameters["hole_radius"].default == d.env.hole_radius
    assert maze_lib.Maze(rows=("1",)).hole_radius == d.env.hole_radius
    # The env's reward and exploration's horizon.
    assert inspect.signature(point_maze.PointMazeHoles.__init__).parameters[
        "reward"].default == d.env.reward
    assert inspect.signature(explore.explore).parameters["horizon"].default == \
        d.explore.explore_horizon
    # The CLI is generated from the config: a flag per field, and no default of its own.
    flags = vars(cli.parser().parse_args([]))
    for sec in C.SECTIONS.values():
        for f in dataclasses.fields(sec):
            if f.metadata["flag"]:
                assert f.name in flags, f.name
                assert flags[f.name] is None, f.name
    given, _ = cli.parse_flags([])
    assert given == {}  # nothing given: the config's defaults stand


def test_every_list_of_names_comes_from_one_definition():
    assert C.COST_FORMS == tuple(C.DEFAULT_MAX_COST) and C.SHAPINGS == shaping.SHAPINGS
    for flag, names in (("cost_form", C.COST_FORMS), ("shaping", C.SHAPINGS),
                        ("reward", point_maze.REWARDS)):
        for name in names:  # each is a choice of its flag
            assert cli.parse_flags([f"--{flag}", name])[0][flag] == name
        listed = ", ".join(repr(n) for n in names)  # and nothing else is
        with pytest.raises(C.ConfigError, match=re.escape(f"(choose from {listed})")):
            cli.parse_flags([f"--{flag}", "no_such_" + flag])


def test_machine_defaults_fill_only_what_is_not_given():
    cfg = C.resolve(C.DEFAULTS.replace(num_envs=128), "gpu")
    assert cfg.ppo.num_envs == 128 and cfg.ppo.num_timesteps == 6_144_000
    cpu = C.resolve(C.DEFAULTS, "cpu")
    assert cpu.ppo.num_envs == 64 and cpu.eval.eval_episodes == 32
    assert cpu.ppo.num_timesteps == 3_276_800


def test_a_fleets_idle_refits_take_50_adam_steps_and_cpu_modes_all_200():
    """1024 envs or more on any machine: an idle refit takes 50 Adam steps, one after a
    fall all 200; CPU mode's 64 envs keep all 200 in every refit; a given flag wins."""
    for platform, envs, want in (("gpu", None, 50), ("cpu", 2048, 50), ("gpu", 512, None),
                                 ("cpu", None, None)):
        cfg = C.resolve(C.DEFAULTS.replace(num_envs=envs), platform)
        assert cfg.shield.shield_refit_idle_steps == want, (platform, envs)
        assert cfg.shield.shield_refit_steps == 200
    given = C.resolve(C.DEFAULTS.replace(shield_refit_idle_steps=200), "gpu")
    assert given.shield.shield_refit_idle_steps == 200


def test_a_gpu_fleet_updates_its_policy_as_often_per_env_step_as_cpu_mode():
    """The GPU's PPO iteration is one unroll of 10 steps per env (20,480 steps at 2048
    envs, CPU mode's iteration), its periodic and final evals one program of 256 episodes,
    and a larger fleet gets a larger batch rather than a refusal."""
    gpu, cpu = C.resolve(C.DEFAULTS, "gpu"), C.resolve(C.DEFAULTS, "cpu")
    assert gpu.ppo.steps_per_iteration == cpu.ppo.steps_per_iteration == 20_480
    assert gpu.ppo.steps_per_iteration // gpu.ppo.num_envs == gpu.ppo.unroll_length == 10
    assert gpu.ppo.num_eval_envs == gpu.eval.eval_episodes == 256
    for n in (4096, 8192, 16384):
        big = C.resolve(C.DEFAULTS.replace(num_envs=n), "gpu")
        assert big.ppo.batch_size * big.ppo.num_minibatches == n  # one unroll per env
    given = C.resolve(C.DEFAULTS.replace(num_envs=4096, batch_size=1024), "gpu")
    assert given.ppo.batch_size == 1024  # a given flag always wins


@pytest.mark.parametrize("flat, message", [
    ({"alpha": -1.0}, "--alpha must be >= 0"),
    ({"discounting": 1.5}, "--discounting must be in (0, 1]"),
    ({"learning_rate": float("nan")}, "--learning_rate must be finite"),
    ({"num_evals": 1}, "--num_evals must be >= 2"),
])
def test_ranges_are_checked_with_the_flag_named(flat, message):
    with pytest.raises(C.ConfigError) as e:
        C.resolve(C.DEFAULTS.replace(**flat), "cpu")
    assert message in str(e.value)


def test_the_default_run_learns_from_its_own_falls_and_places_no_robot_in_a_hole():
    """Safe by default: ``python3 train.py`` is the online shield (Algorithm 1's refit every
    PPO iteration) from an empty D with the safety filter, so every unsafe record is a fall
    a robot drove into; the paper's placed exploration is one flag away, and even then an
    exploration needs ``--explore_start anywhere`` to place a robot in a hole."""
    for platform in ("cpu", "gpu"):
        cfg = C.resolve(C.DEFAULTS, platform)
        assert cfg.shield.shield == "online" and cfg.shield.shield_refit_every == 1
        assert cfg.explore.explore_samples == 0
        assert cfg.filter.safety_filter == "vae" and cfg.shaping.shaping == "vae"
    paper = C.resolve(C.DEFAULTS.replace(shield="pretrained"), "cpu")
    assert paper.explore.explore_samples == 1_000_000
    assert paper.explore.explore_start == "floor"  # a walk starts on the floor
    placed = C.resolve(C.DEFAULTS.replace(shield="pretrained", explore_start="anywhere"), "cpu")
    assert placed.explore.explore_start == "anywhere"
    # Plain PPO explores nothing.
    assert C.resolve(C.DEFAULTS.replace(shaping="none"), "cpu").explore.explore_samples == 0


#: Parameter names that stand for a config field under another name, per module (a name
#: means different things in different modules: ``start`` is exploration's start there and
#: a step count in the progress bar).
ALIASES = {
    "brax_safe.explore": {"start": "explore_start", "horizon": "explore_horizon"},
    "brax_safe.shaping": {"form": "cost_form"},
    "brax_safe.shield": {"form": "cost_form", "latent_dim": "shield_latent_dim",
                         "learning_rate": "shield_lr", "batch_size": "shield_batch_size",
                         "steps": "shield_steps"},
    "brax_safe.safety_filter": {"margin": "filter_margin", "points": "filter_points",
                                "fallback": "filter_fallback", "threshold": "filter_threshold"},
    "brax_safe.lagrangian": {"kp": "lagrangian_kp", "ki": "lagrangian_ki",
                             "kd": "lagrangian_kd", "ema": "lagrangian_ema"},
    "brax_safe.online_shield": {"refit_idle": "shield_refit_idle",
                                "idle_steps": "shield_refit_idle_steps",
                                "capacity": "shield_reservoir",
                                "fall_radius": "filter_fall_radius"},
    "brax_safe.policy": {"deterministic": "deterministic_eval"},
    "brax_safe.evaluate": {"deterministic": "deterministic_eval"},
    "brax_safe.tools.shield_coverage": {"threshold": "filter_threshold",
                                        "margin": "filter_margin"},
}
#: Defaults that share a config field's name and mean something else, with why.
NOT_SETTINGS = {
    # how a saved exploration was made, for files older than the field: not a setting
    ("brax_safe.explore.Exploration", "start"),
    # sampling points away from the walls, not the filter's margin
    ("brax_safe.explore.sample_free_points", "margin"),
    ("brax_safe.explore.sample_floor_points", "margin"),
}


def _defaults():
    """``(where, name, default)`` of every public function, method and dataclass field of
    ``brax_safe`` and ``envs`` (their tools too) with a default."""
    import importlib
    import pkgutil

    import brax_safe
    import envs

    for pkg in (brax_safe, envs):
        for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
            if m.name.endswith(("__main__", ".config")):
                continue
            mod = importlib.import_module(m.name)
            for name, obj in vars(mod).items():
                if name.startswith("_") or getattr(obj, "__module__", None) != mod.__name__:
                    continue
                fns = [obj] if inspect.isfunction(obj) else []
                if inspect.isclass(obj):
                    if dataclasses.is_dataclass(obj):
                        for f in dataclasses.fields(obj):
                            if f.default is not dataclasses.MISSING:
                                yield mod.__name__, f"{mod.__name__}.{name}", f.name, f.default
                    fns = [fn for n, fn in vars(obj).items() if inspect.isfunction(fn) and (
                        not n.startswith("_") or (n == "__init__"
                                                  and not dataclasses.is_dataclass(obj)))]
                for fn in fns:
                    for p in inspect.signature(fn).parameters.values():
                        if p.default is not inspect.Parameter.empty:
                            yield mod.__name__, f"{mod.__name__}.{name}", p.name, p.default


def test_every_library_default_that_the_config_also_sets_agrees_with_it():
    """A function called from Python gets what train.py gets: where a parameter is a config
    field (by its name, or its module's alias for it), its default is the config's, or
    None (the caller's, or the run's, then)."""
    flat = C.DEFAULTS.flat()
    checked, wrong = 0, []
    for module, where, name, default in _defaults():
        field = ALIASES.get(module, {}).get(name) or (name if name in flat else None)
        if field is None or default is None or flat[field] is None:
            continue
        if (where, name) in NOT_SETTINGS:
            continue
        checked += 1
        if default != flat[field]:
            wrong.append(f"{where}({name}={default!r}) but --{field} {flat[field]!r}")
    assert not wrong, wrong
    assert checked >= 30  # the walk reaches the library (VAEConfig, the filter, the PID, ...)


def test_the_step_budget_follows_the_mazes_route_unless_given(tmp_path):
    """``--num_timesteps``' default grows with the safe route (the default maze keeps the
    machine's), for a suite maze and a maze file alike; a given budget stands."""
    from envs.maze import load_maze

    cpu = C.resolve(C.DEFAULTS, "cpu")
    base = cpu.ppo.num_timesteps
    default = C.budget_for_maze(cpu, load_maze("default"), given=False)
    large = C.budget_for_maze(cpu, load_maze("large"), given=False)
    assert default.ppo.num_timesteps == base
    assert large.ppo.num_timesteps >= 2 * base - cpu.ppo.steps_per_iteration
    assert large.ppo.num_timesteps % cpu.ppo.steps_per_iteration == 0
    assert C.budget_for_maze(cpu, load_maze("large"), given=True).ppo.num_timesteps == base
    # A maze file by path: its own route, three times the default's here (past the start
    # curriculum's floor of 2.5).
    long = tmp_path / "long.txt"
    long.write_text(" ".join("1" * 27) + "\n"
                    + " ".join("1R" + "0" * 23 + "G1") + "\n"
                    + " ".join("1" * 27) + "\n")
    maze = load_maze(str(long))
    scale = maze.route_length(safe=True) / load_maze("default").route_length(safe=True)
    own = C.budget_for_maze(cpu, maze, given=False).ppo.num_timesteps
    assert scale > 2.9 and abs(own - scale * base) <= cpu.ppo.steps_per_iteration


@pytest.mark.parametrize("maze", ["narrow", "field", "zigzag"])
def test_a_maze_with_the_start_curriculum_gets_at_least_2_5_times_the_default_budget(maze):
    """``narrow`` and ``field`` (13 m: 1.6 times the default maze's route) and ``zigzag``
    (18 m: 2.25 times) get the start curriculum by default and with it 2.5 times the
    default's steps, ``large``'s (16 m); without the curriculum their route's share;
    ``rooms`` (12 m, no curriculum) 1.5."""
    from envs.maze import load_maze

    cpu = C.resolve(C.DEFAULTS, "cpu")
    base, it = cpu.ppo.num_timesteps, cpu.ppo.steps_per_iteration
    steps = C.budget_for_maze(cpu, load_maze(maze), given=False).ppo.num_timesteps
    assert steps == C.budget_for_maze(cpu, load_maze("large"), given=False).ppo.num_timesteps
    assert 2.5 * base <= steps < 2.5 * base + it
    route = load_maze(maze).route_length(safe=True) / load_maze("default").route_length(safe=True)
    off = C.budget_for_maze(cpu.replace(start_curriculum="off"), load_maze(maze), given=False)
    assert route * base <= off.ppo.num_timesteps < route * base + it
    rooms = C.budget_for_maze(cpu, load_maze("rooms"), given=False).ppo.num_timesteps
    assert 1.5 * base <= rooms < 1.5 * base + it


def test_several_hosts_are_refused_in_one_line_naming_why():
    """On several hosts the training totals would be host 0's scaled up (Brax averages the
    loss's metrics over one host's devices): the run is refused, not miscounted."""
    cfg = C.resolve(C.DEFAULTS.replace(num_envs=64), "cpu")
    assert C.check_devices(cfg, 1, 1) == 1
    with pytest.raises(C.ConfigError, match="2 hosts: brax-safe trains on the devices of one"):
        C.check_devices(cfg, 1, 2)
