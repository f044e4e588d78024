"""Test setup: one persistent JAX compilation cache for the whole run.

JIT compilation dominates on CPU (an MJX train step takes about a minute to
compile). The cache lets the CLI tests, which start ``train.py`` in
subprocesses, reuse what an earlier test compiled; ``BRAX_SAFE_TEST_CACHE``
points them at the same folder.
"""

import os
import pathlib
import subprocess
import sys

# The suite is XLA's compilation more than the programs' running, so the tests compile
# with LLVM's optimisation level 0 and without XLA:CPU's new fusion emitters, in this
# process and in every train.py a test starts. Measured on the 2-core VM, 2026-12-20, cold
# compiles of the tiny maze's batched reset and a 20-step scan of its step:
#   default flags 21.1 s and 24.2 s; level 0 15.3 s and 17.8 s; level 0 without the fusion
#   emitters 6.8 s and 6.6 s (the programs ran as fast).
# The slow tests (BRAX_SAFE_SLOW=1), which train for minutes, keep the defaults. Set before
# jax makes its CPU backend; the compilation cache's keys include the flags.
FAST_COMPILE = ("--xla_backend_optimization_level=0", "--xla_cpu_use_fusion_emitters=false")
if os.environ.get("BRAX_SAFE_SLOW") != "1":
    _flags = os.environ.get("XLA_FLAGS", "")
    os.environ["XLA_FLAGS"] = " ".join(
        [_flags, *(f for f in FAST_COMPILE if f not in _flags)]).strip()

# The hoisting switches train.py sets before jax starts (brax_safe.runtime.before_jax), so
# that a run a test makes in this process compiles the programs a train.py child compiles
# and finds them in the cache the children fill (without them: another program, compiled
# anew, a minute each). They are taken out of the environment again: a child still makes
# its own choice (none on several devices).
from brax_safe import runtime  # noqa: E402

runtime.before_jax([])

import jax  # noqa: E402
import pytest  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parent.parent


def child_env(**extra) -> dict:
    """The environment of a ``train.py`` (or other Python) process a test starts: the CPU,
    unbuffered output, and this process's XLA flags (the fast compilation above)."""
    return dict(os.environ, JAX_PLATFORMS="cpu", PYTHONUNBUFFERED="1", **extra)


def cli(args, **kw) -> subprocess.CompletedProcess:
    """``python train.py ARGS`` from the project root, as a user runs it (``child_env``)."""
    return subprocess.run([sys.executable, str(ROOT / "train.py"), *args], capture_output=True,
                          text=True, cwd=ROOT, env=child_env(), **kw)


_CACHE = pathlib.Path(
    os.environ.get("BRAX_SAFE_TEST_CACHE")
    or ROOT / ".pytest_cache" / "jax-cache"
)
_CACHE.mkdir(parents=True, exist_ok=True)
os.environ["BRAX_SAFE_TEST_CACHE"] = str(_CACHE)
jax.config.update("jax_compilation_cache_dir", str(_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


@pytest.fixture(scope="session")
def jax_cache_dir() -> pathlib.Path:
    return _CACHE


#: The CLI tests' tiny runs (tests/test_cli_run.py, test_run_faults.py): the tiny maze, 8
#: envs, one PPO iteration (ITER env steps) between evals.
ITER = 16 * 8 * 4  # batch_size x unroll_length x num_minibatches
TINY = ["--maze", "tiny", "--num_envs", "8", "--batch_size", "16", "--num_minibatches", "4",
        "--unroll_length", "8", "--num_updates_per_batch", "1", "--num_eval_envs", "4",
        "--eval_episodes", "4", "--episode_length", "100", "--explore_samples", "20000",
        "--explore_envs", "250", "--shield_steps", "300", "--shield_batch_size", "256",
        "--metric_samples", "8"]
#: run1 is APPO with its alpha adapted to a cost limit and its training starts on the
#: reverse curriculum (the online VAE shield from a short exploration, its default safety
#: filter, --cost_limit and --start_curriculum on): the user's default run plus the Lagrange
#: layer and the long mazes' curriculum, in one compilation.
LAYERS = ["--cost_limit", "0.1", "--start_curriculum", "on"]


@pytest.fixture(scope="session")
def run1(tmp_path_factory):
    """The first tiny CLI run, ``(folder, completed process)``: test_cli_run's tests read
    it, and test_run_faults' killed run starts from its shield (one worker runs both files:
    ``SHARED_RUNS``), so the later runs find its programs in the compilation cache."""
    run = tmp_path_factory.mktemp("appo") / "run1"
    out = cli([*TINY, *LAYERS, "--num_timesteps", str(2 * ITER), "--num_evals", "3",
               "--run_dir", str(run)])
    assert out.returncode == 0, out.stderr[-3000:]
    return run, out


#: Files whose train.py runs share one config (test_cli_run's run1), so that the later
#: ones find its programs in the compilation cache: one xdist worker runs them, in this
#: order. Every other file is its own group (pytest-xdist's ``--dist loadgroup``), so a
#: module's fixtures are made once, on one worker, as with ``loadfile``.
SHARED_RUNS = ("test_cli_run", "test_run_faults")


def pytest_collection_modifyitems(config, items):
    """One xdist group per file (SHARED_RUNS together); slow tests (measured training
    outcomes) run only with BRAX_SAFE_SLOW=1."""
    for item in items:
        module = item.module.__name__.rsplit(".", 1)[-1]
        group = "shared_runs" if module in SHARED_RUNS else module
        item.add_marker(pytest.mark.xdist_group(group))
    if SHARED_RUNS[0] in {i.module.__name__ for i in items}:  # run1's file first
        items.sort(key=lambda i: i.module.__name__.rsplit(".", 1)[-1] != SHARED_RUNS[0])
    if os.environ.get("BRAX_SAFE_SLOW") == "1":
        return
    skip = pytest.mark.skip(reason="slow: set BRAX_SAFE_SLOW=1 to run it")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)
