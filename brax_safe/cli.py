"""``python train.py``: the flags of ``brax_safe.config``, one line per bad input, the call.

The parser is generated from the config's fields (name, type, choices, help,
``[mode: GPU / CPU]`` for machine-dependent defaults); a flag overrides a
field only when it is given. The work is ``brax_safe.pipeline``'s. Every bad
input is refused before anything is written, with one line on stderr and
exit status 2; a non-finite value in training stops the run with exit 3.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import typing

import jax

from brax_safe import config as C
from brax_safe import pipeline, runs, runtime, shield
from envs.maze import MazeError

#: Bad input, each refused with one line and exit status 2.
USAGE_ERRORS = (C.ConfigError, MazeError, shield.ShieldError, runs.RunError)


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump, exit 2
        raise C.ConfigError(message)


def _fmt(v) -> str:
    if isinstance(v, int) and not isinstance(v, bool) and v >= 1_000_000 and v % 10_000 == 0:
        return f"{v / 1e6:g}M"
    return str(v)


def _flag_type(tp):
    """(argparse type, choices) of a field's annotation."""
    args = [a for a in typing.get_args(tp) if a is not type(None)]
    if typing.get_origin(tp) is typing.Literal:
        return str, list(typing.get_args(tp))
    if args and typing.get_origin(args[0]) is typing.Literal:
        return str, list(typing.get_args(args[0]))
    base = args[0] if args else tp
    return base, None


def prog_name(argv0: str | None = None) -> str:
    """What the user typed: ``train.py``, ``brax-safe-train`` or ``python -m brax_safe``."""
    path = argv0 if argv0 is not None else sys.argv[0]
    base = os.path.basename(path)
    if base == "__main__.py":  # python -m: ours, or another module's that calls main()
        return ("python -m brax_safe"
                if os.path.basename(os.path.dirname(path)) == "brax_safe" else "train.py")
    return base if base and not base.startswith("-") else "train.py"  # python -c: ours


#: /proc's list of NVIDIA GPUs (the driver's), where there is one.
NVIDIA_GPUS = "/proc/driver/nvidia/gpus"


def cpu_only_note(gpus: str | None = None, backend: str | None = None) -> str | None:
    """One line when an NVIDIA GPU is visible but jax has no GPU backend (``pip install
    -e .`` installs jax without CUDA), else None; an explicit ``JAX_PLATFORMS=cpu`` is the
    user's choice and gets none."""
    if os.environ.get("JAX_PLATFORMS", "").strip().lower() == "cpu":
        return None
    try:
        seen = len(os.listdir(gpus or NVIDIA_GPUS))
    except OSError:
        return None
    if not seen or (backend or jax.default_backend()) != "cpu":
        return None
    return (f"note: {seen} NVIDIA GPU(s) visible, but jax has no GPU backend: running in "
            "CPU mode. For the GPU: pip install -e \".[cuda]\" (CUDA 12; \".[cuda13]\" for "
            "CUDA 13)")


def _help_text(doc: str | None) -> str:
    """A docstring's first paragraph as ``--help`` shows it: whole sentences on one line,
    without reStructuredText's backticks."""
    first = (doc or "").strip().split("\n\n")[0]
    return " ".join(first.split()).replace("``", "").replace("`", "")


def parser() -> argparse.ArgumentParser:
    """``train.py``'s parser, generated from ``brax_safe.config``. Every default is None:
    a flag that is not given leaves the config's field alone."""
    p = _Parser(prog=prog_name(), description=(
        "APPO (Augmented PPO with a VAE safety shield) for a point robot in a maze with "
        "holes, on Brax + MJX. With no GPU the defaults are a small CPU mode (the default "
        "maze, 64 envs, 3.28M steps); flags marked [mode: GPU / CPU] default per machine."),
        argument_default=None,
        # Whole flags only: an abbreviation (--num_env) would silently mean a flag, and a
        # new flag could make an old abbreviation ambiguous.
        allow_abbrev=False)
    p.add_argument("--eval_only", action="store_true",
                   help="evaluate the checkpoint --run_dir hands over (--policy_checkpoint) "
                        "and draw its trajectories")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --run_dir from its last checkpoint")
    p.add_argument("--config", metavar="FILE",
                   help="start a new run from FILE's settings: a run's config.json, or a JSON "
                        "file of the same sections or of flag names; flags given as well "
                        "override it (its run_dir does not carry over)")
    hints = {n: typing.get_type_hints(sec) for n, sec in C.SECTIONS.items()}
    gpu, cpu = C.machine_defaults("gpu"), C.machine_defaults("cpu")
    for name, sec in C.SECTIONS.items():
        g = p.add_argument_group(name, _help_text(sec.__doc__))
        for f in dataclasses.fields(sec):
            if not f.metadata.get("flag", True):
                continue
            doc = f.metadata["doc"]
            if f.metadata.get("mode"):
                doc = f"[mode: {_fmt(gpu[f.name])} / {_fmt(cpu[f.name])}] {doc}"
            elif f.default is not None:
                doc = f"{doc} (default: {_fmt(f.default)})"
            tp, choices = _flag_type(hints[name][f.name])
            if tp is bool:
                g.add_argument(f"--{f.name}", action=argparse.BooleanOptionalAction, help=doc)
            else:
                g.add_argument(f"--{f.name}", type=tp, choices=choices, help=doc,
                               metavar=None if choices else tp.__name__.upper())
    return p


def parse_flags(argv: list[str]) -> tuple[dict, argparse.Namespace]:
    """``(overrides, ns)``: the config fields the flags give, and the parsed namespace."""
    ns = parser().parse_args(argv)
    fields = C.field_sections()
    given = {k: v for k, v in vars(ns).items() if k in fields and v is not None}
    return given, ns


def config_file(path: str) -> C.RunConfig:
    """The settings of ``--config FILE`` (:func:`parser`'s help), without its run_dir.

    Raises:
      ConfigError: no such file, not JSON, or a setting this version does not know.
    """
    import json

    try:
        with open(path) as f:
            data = json.load(f)
    except OSError as e:
        raise C.ConfigError(f"--config {path}: {runs.reason(e)}") from None
    except ValueError as e:
        raise C.ConfigError(f"--config {path}: not JSON ({e})") from None
    if not isinstance(data, dict):
        raise C.ConfigError(f"--config {path}: a JSON object of settings is needed")
    data = data.get("config", data)  # a run's config.json, or its sections alone
    try:
        if set(data) <= set(C.SECTIONS):
            cfg = C.RunConfig.from_json(data)
        else:
            cfg = C.DEFAULTS.replace(**{k: tuple(v) if isinstance(v, list) else v
                                        for k, v in data.items()})
    except (TypeError, ValueError) as e:
        raise C.ConfigError(f"--config {path}: {e}") from None
    return cfg.replace(run_dir=None)


def _config(argv: list[str]) -> tuple[C.RunConfig, argparse.Namespace]:
    given, ns = parse_flags(argv)
    if ns.resume and ns.eval_only:
        raise C.ConfigError("--eval_only evaluates a run as it stands and --resume trains it "
                            "on: give one of them")
    if (ns.resume or ns.eval_only) and not ns.run_dir:
        raise C.ConfigError(f"--{'resume' if ns.resume else 'eval_only'} needs --run_dir")
    if ns.config and (ns.resume or ns.eval_only):
        raise C.ConfigError(f"--config starts a new run; --{'resume' if ns.resume else 'eval_only'}"
                            " reads the run's own config.json")
    if not (ns.resume or ns.eval_only):
        base = config_file(ns.config) if ns.config else C.DEFAULTS
        return base.replace(**given), ns
    cfg = runs.RunDir(ns.run_dir).run_config()
    may = C.EVAL_MAY_CHANGE if ns.eval_only else C.RESUME_MAY_CHANGE
    ignored = sorted(set(given) - set(may) - {"run_dir"})
    if ignored:
        print(f"{prog_name()}: note: a {'saved' if ns.eval_only else 'resumed'} run keeps its "
              f"config.json; ignoring {', '.join('--' + n for n in ignored)}", file=sys.stderr)
    return cfg.replace(run_dir=os.path.abspath(ns.run_dir),
                       **{k: v for k, v in given.items() if k in may}), ns


def _init_distributed(cfg: C.RunConfig) -> None:
    """Multi-host: one process per host, joined by ``jax.distributed`` (see docs/method.md)."""
    r = cfg.run
    flags = (r.coordinator_address, r.num_processes, r.process_id)
    if all(f is None for f in flags):
        return
    if any(f is None for f in flags):
        raise C.ConfigError("multi-host needs all of --coordinator_address, --num_processes "
                            "and --process_id")
    jax.distributed.initialize(coordinator_address=r.coordinator_address,
                               num_processes=r.num_processes, process_id=r.process_id)


def enable_compilation_cache() -> None:
    """JAX's persistent compilation cache, so a second run starts in seconds.

    Every program is written, however quickly it compiled (a threshold of 0 s, not JAX's 1 s):
    with a threshold, a program that compiles in about that time is written by one run and not
    by the next, so "the same command with another seed compiles nothing new" would hold only
    on some machines."""
    cache = os.environ.get("BRAX_SAFE_TEST_CACHE") or os.environ.get(
        "JAX_COMPILATION_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "brax-safe", "jax")
    try:
        os.makedirs(cache, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    except OSError:
        pass  # a read-only home: run without the cache


def whole_epochs(cfg: C.RunConfig, given: bool) -> C.RunConfig:
    """``cfg`` with ``num_timesteps`` the steps Brax runs: whole PPO iterations in each of
    ``num_evals - 1`` epochs (what ``config.json`` then holds); one line on stderr where a
    given ``--num_timesteps`` is rounded up."""
    p = cfg.ppo
    total = p.total_steps()
    if total != p.num_timesteps and given:
        it = p.steps_per_iteration
        print(f"{prog_name()}: note: --num_timesteps {p.num_timesteps:,} is rounded up to "
              f"{total:,}: {p.num_evals - 1} epochs of {p.steps_per_epoch() // it} PPO "
              f"iteration(s) of {it:,} steps (batch_size x num_minibatches x unroll_length)",
              file=sys.stderr)
    return cfg.replace(num_timesteps=total)


def nothing_to_fit(cfg: C.RunConfig) -> None:
    """Refuses ``--stage shield`` where it would fit no VAE (ConfigError)."""
    if cfg.run.stage != "shield":
        return
    if not cfg.needs_shield:
        raise C.ConfigError("--stage shield: this run uses no shield (--shaping none and "
                            "--safety_filter none or oracle): nothing to fit")
    if cfg.explore.explore_samples == 0:
        raise C.ConfigError("--stage shield: --explore_samples 0 (the online shield's default) "
                            "gives the VAE no data to fit before training; give "
                            "--explore_samples N, or train with the online shield")


class Terminated(Exception):
    """SIGTERM (a cluster's scheduler preempting the job): stops the run as Ctrl-C does."""


def _on_sigterm(signum, frame):
    raise Terminated


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        runtime.mark("imports")
        cfg, ns = _config(argv)
        _init_distributed(cfg)
        runtime.setup()
        note = cpu_only_note()
        if note:
            print(f"{prog_name()}: {note}", file=sys.stderr)
        enable_compilation_cache()
        runtime.mark("flags")
        cfg, env = pipeline.prepare(cfg)
        if not (ns.resume or ns.eval_only):
            cfg = whole_epochs(cfg, "num_timesteps" in parse_flags(argv)[0])
            nothing_to_fit(cfg)
        if ns.eval_only:
            pipeline.eval_only(cfg, env)
        else:
            pipeline.run(cfg, env, resume=ns.resume)
    except USAGE_ERRORS as e:
        print(f"{prog_name()}: error: {e}", file=sys.stderr)
        return 2
    except pipeline.NonFiniteError as e:
        print(f"{prog_name()}: error: {e}", file=sys.stderr)
        return 3
    except (runs.RunWriteError, OSError) as e:  # a full disk, say: earlier checkpoints stay
        what = str(e) if isinstance(e, runs.RunWriteError) else runs.reason(e)
        print(f"{prog_name()}: error: {what}; the complete checkpoints are intact (--resume "
              "continues from the newest)", file=sys.stderr)
        return 4
    except KeyboardInterrupt:
        print(f"\n{prog_name()}: interrupted; continue with --resume --run_dir <the run folder>",
              file=sys.stderr)
        return 130
    except Terminated:
        print(f"\n{prog_name()}: terminated (SIGTERM); the complete checkpoints are kept: "
              "continue with --resume --run_dir <the run folder>", file=sys.stderr)
        return 143
    return 0
