"""One GPU call's share of a run longer than a call may be: ``python -m
brax_safe.tools.segment SECONDS RUN_DIR [train.py's flags]``.

Trains ``RUN_DIR`` for at most ``SECONDS`` (with the flags given; a ``RUN_DIR`` that holds a
``config.json`` is continued with ``--resume``, the README's "continue a killed run"), then
stops it with Ctrl-C (SIGINT; SIGKILL a minute later) and writes to ``$OUT`` (``--out``)
what the next call's ``--resume`` needs, as ``run.tar.gz``: ``config.json``, the metrics,
the events files, the newest checkpoint with its online shield (``online_shield/<step>.npz``),
the shield's folders, the figures and ``summary.json`` where the run ended; the compilation
cache as ``cache.tar.gz``; ``segment.log`` (the command, train.py's output, its status) and
``machine.txt`` (:func:`brax_safe.tools.jobs.describe_machine`). Unpack ``run.tar.gz`` in the
project root and carry ``RUN_DIR`` to the next call::

  python -m brax_safe.tools.segment 300 runs/batch/big_s0 --num_envs 2048 --maze big
  python -m brax_safe.tools.segment 300 runs/batch/big_s0   # the next call

Resume restores the parameters, the normaliser, the reach, D and the VAE; Adam's moments and
the env states start afresh at each segment (docs/method.md "Resume: what it keeps").
Until 2026-12-23 this was ``results/mazes/gpu/segment.sh`` (commit 1a865ce), the same steps.
"""

from __future__ import annotations

import argparse
import glob
import os
import signal
import subprocess
import sys
import tarfile
import time

from brax_safe import tools
from brax_safe.tools.jobs import describe_machine

#: A run folder's entries that the next segment's ``--resume`` reads, or that report it.
KEEP = ("*.json", "metrics*.jsonl", "events.out.tfevents.*", "*.png", "shield",
        "shield_online")


def command(run_dir: str, flags: list[str]) -> list[str]:
    """train.py's command line: a new run with ``flags``, or ``--resume`` of ``run_dir``."""
    if os.path.exists(os.path.join(run_dir, "config.json")):
        return [sys.executable, "train.py", "--resume", "--run_dir", run_dir]
    return [sys.executable, "train.py", "--run_dir", run_dir, *flags]


def resume_files(run_dir: str) -> list[str]:
    """What ``run.tar.gz`` holds: :data:`KEEP`, the newest checkpoint (the resume's) and the
    one the run would hand over (``runs.kept_step``, where another), each with its shield."""
    from brax_safe import runs

    keep = sorted({p for pattern in KEEP for p in glob.glob(os.path.join(run_dir, pattern))})
    run = runs.RunDir(run_dir)
    steps = [s for s, _ in run.checkpoints()]
    if not steps:
        return keep
    try:
        cost_limit = run.read_config()["config"]["shaping"].get("cost_limit")
    except (runs.RunError, KeyError, TypeError, ValueError):  # none or damaged: by success
        cost_limit = None
    kept = runs.kept_step(run.history(), steps, cost_limit)
    for step in sorted({steps[-1], kept[0] if kept else steps[-1]}):
        keep.append(run.checkpoint_path(step))
        if os.path.exists(run.online_state(step)):
            keep.append(run.online_state(step))
    return keep


def main(argv: list[str] | None = None) -> int:
    p = tools.Parser("segment", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("seconds", type=float, help="the most seconds train.py runs")
    p.add_argument("run_dir", help="the run folder (continued where it has a config.json)")
    p.add_argument("--out", default=os.environ.get("OUT", "/tmp/out"),
                   help="where the archives go (default: $OUT)")
    args, flags = p.parse_known_args(argv)
    os.makedirs(args.out, exist_ok=True)
    describe_machine(os.path.join(args.out, "machine.txt"))
    cache = os.path.abspath(".jax-cache")
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=cache, PYTHONUNBUFFERED="1")
    cmd = command(args.run_dir, flags)
    t0 = time.time()
    with open(os.path.join(args.out, "segment.log"), "w") as log:
        log.write(" ".join(cmd) + "\n")
        log.flush()
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
        try:
            status = proc.wait(timeout=args.seconds)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGINT)  # train.py: "interrupted; continue with --resume"
            try:
                status = proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
                status = proc.wait()
        log.write(f"rc={status} after {time.time() - t0:.0f} s\n")
    with tarfile.open(os.path.join(args.out, "run.tar.gz"), "w:gz") as tar:
        for path in resume_files(args.run_dir):
            tar.add(path)
    if os.path.isdir(cache):
        with tarfile.open(os.path.join(args.out, "cache.tar.gz"), "w:gz") as tar:
            tar.add(cache, arcname=".jax-cache")
    return 0


if __name__ == "__main__":
    sys.exit(main())
