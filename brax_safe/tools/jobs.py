"""Run a jobs file, a few commands at a time, and bring their small results back as one
archive: ``python -m brax_safe.tools.jobs JOBS [--parallel N] [--limit S]``.

A jobs file holds one shell command per line (blank lines and ``#`` comments skipped),
each run from the project root; a command that makes a run folder names it with
``--run_dir runs/batch/<name>``. Every command shares one persistent compilation cache
(``JAX_COMPILATION_CACHE_DIR``), and on a GPU each gets ``0.9 / N`` of its memory
(``XLA_PYTHON_CLIENT_MEM_FRACTION``). Measured on an H100 (2026-12-16, an earlier
default): one APPO run alone trained at 1.13M steps/s and took 194 s; four side by side
finished in 541 s against 776 s one after another (1.4x, their compilations and set-up
overlapping); ten side by side left every run unfinished after 520 s. So ``--parallel``
defaults to 3.

It writes ``$OUT/batch.tar.gz`` (``--out``): the machine (``_logs/machine.txt``: the GPU's
name and driver where there is one, Python's and the libraries' versions, the commit),
every command's log (``runs/batch/_logs/<run>.log``, appended to by a second try)
and, from ``runs/batch``, each run's ``summary.json``, ``metrics.jsonl``, ``config.json``,
``shield_metrics.json`` and figures; the archive is rewritten after each command ends, so
a call cut short still brings back what finished. A machine can be taken back mid-call:
keep one call's jobs under about 6 minutes. Try a jobs file on the CPU at tiny sizes
first (``--append "--num_timesteps 4096 ..."``).
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import tarfile
import threading
import time

from brax_safe import tools

KEEP = ("summary.json", "metrics.jsonl", "config.json", "shield_metrics.json")


def read_jobs(path: str) -> list[str]:
    with open(path) as f:
        return [line.strip() for line in f if line.strip() and not line.lstrip().startswith("#")]


def log_name(i: int, cmd: str) -> str:
    """A job's log: ``<name>.log`` for a command that makes ``--run_dir runs/batch/<name>``
    (two jobs files run at once keep apart), else ``job<i>.log``."""
    m = re.search(r"--run_dir\s+runs/batch/([\w.+-]+)", cmd)
    return f"{m.group(1)}.log" if m else f"job{i}.log"


def archive(out: str, batch: str = os.path.join("runs", "batch")) -> str:
    """``out/batch.tar.gz`` of the batch's logs and each run's small files."""
    os.makedirs(out, exist_ok=True)
    path = os.path.join(out, "batch.tar.gz")
    tmp = path + ".tmp"
    with tarfile.open(tmp, "w:gz") as tar:
        for root, _, files in os.walk(batch):
            for name in sorted(files):
                if name in KEEP or name.endswith(".png") or root.endswith("_logs"):
                    tar.add(os.path.join(root, name))
    os.replace(tmp, path)
    return path


def describe_machine(path: str) -> None:
    """Writes what ran the batch: ``nvidia-smi``'s GPU name and driver (or "no GPU"), the
    CPU count, Python's and the libraries' versions and the commit."""
    lines = []
    try:
        q = subprocess.run(["nvidia-smi", "--query-gpu=name,driver_version,memory.total",
                            "--format=csv,noheader"], capture_output=True, text=True,
                           timeout=30)
        lines.append(q.stdout.strip() or "no GPU")
    except (OSError, subprocess.TimeoutExpired):
        lines.append("no GPU")
    lines.append(f"{os.cpu_count()} CPUs")
    code = ("import sys, jax, brax, mujoco, flax, optax; print(sys.version.split()[0], 'jax',"
            " jax.__version__, 'brax', brax.__version__, 'mujoco', mujoco.__version__, 'flax',"
            " flax.__version__, 'optax', optax.__version__)")
    v = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    lines.append((v.stdout or v.stderr).strip().splitlines()[-1] if (v.stdout or v.stderr)
                 else "versions unknown")
    g = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True)
    lines.append(g.stdout.strip() or "no git commit")
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")


def run_jobs(jobs: list[str], parallel: int, limit: float, out: str, append: str = "",
             batch: str = os.path.join("runs", "batch")) -> list[tuple[int, str, int, float]]:
    """Runs ``jobs`` ``parallel`` at a time; returns ``(index, command, status, seconds)``
    per job (status 124 past ``limit`` seconds)."""
    logs = os.path.join(batch, "_logs")
    os.makedirs(logs, exist_ok=True)
    describe_machine(os.path.join(logs, "machine.txt"))
    env = dict(os.environ, PYTHONUNBUFFERED="1",
               XLA_PYTHON_CLIENT_MEM_FRACTION=str(round(0.9 / parallel, 3)))
    env.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.abspath(".jax-cache"))
    done, lock, slots = [], threading.Lock(), threading.Semaphore(parallel)

    def one(i: int, cmd: str) -> None:
        full = f"{cmd} {append}".strip()
        t0 = time.time()
        # Appended to: a second try of a run (refused where its folder is there, or a
        # --resume) keeps the first one's log above its own.
        with open(os.path.join(logs, log_name(i, cmd)), "a") as log:
            log.write(f"# {time.strftime('%Y-%m-%d %H:%M:%S')} {full}\n")
            log.flush()
            # Its own process group, so that a command past its limit is stopped whole
            # (the shell and the train.py it started).
            proc = subprocess.Popen(full, shell=True, stdout=log, stderr=subprocess.STDOUT,
                                    env=env, start_new_session=True)
            try:
                status = proc.wait(timeout=limit)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
                status = 124
        seconds = time.time() - t0
        with lock:
            done.append((i, full, status, seconds))
            with open(os.path.join(logs, "status.txt"), "a") as f:
                f.write(f"job{i} rc={status} {full[:160]} ({seconds:.0f} s)\n")
            archive(out, batch)
        slots.release()

    threads = []
    for i, cmd in enumerate(jobs, 1):
        slots.acquire()
        t = threading.Thread(target=one, args=(i, cmd))
        t.start()
        threads.append(t)
    for t in threads:
        t.join()
    archive(out, batch)
    return sorted(done)


def main(argv: list[str] | None = None) -> int:
    p = tools.Parser("jobs", description=__doc__.splitlines()[0])
    p.add_argument("jobs", help="the jobs file: one shell command per line")
    p.add_argument("--parallel", type=int, default=3, help="commands at a time (default 3)")
    p.add_argument("--limit", type=float, default=540.0,
                   help="seconds per command before it is stopped (default 540)")
    p.add_argument("--out", default=os.environ.get("OUT", "runs/batch_out"),
                   help="where batch.tar.gz goes (default: $OUT)")
    p.add_argument("--append", default="", help="flags added to every command (a tiny try)")
    args = p.parse_args(argv)
    if args.parallel < 1 or args.limit <= 0:
        tools.fail("jobs", "--parallel must be >= 1 and --limit > 0")
        return 2
    try:
        jobs = read_jobs(args.jobs)
    except OSError as e:
        tools.fail("jobs", f"{args.jobs}: {e.strerror}")
        return 2
    t0 = time.time()
    done = run_jobs(jobs, args.parallel, args.limit, args.out, args.append)
    print(f"all {len(done)} jobs done in {time.time() - t0:.0f} s, {args.parallel} at a time")
    for i, cmd, status, seconds in done:
        print(f"job{i} rc={status} ({seconds:.0f} s) {cmd[:140]}")
    print(os.path.join(args.out, "batch.tar.gz"))
    return 0 if all(s == 0 for _, _, s, _ in done) else 1


if __name__ == "__main__":
    sys.exit(main())
