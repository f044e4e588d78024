"""A run folder survives faults: a kill during a checkpoint write, a damaged checkpoint, a
damaged config.json, two processes on one folder. (A write that fails, a full disk, is
test_appo's, at the checkpoint guard, and test_cli_features', at the exit status: a resume
in this process to reach it cost 40 s of tracing.)

One tiny run is killed by SIGKILL while it writes a checkpoint; each test works on its own
copy of that folder. Each fault gets one line and its exit status; the resume after the
kill and a damaged checkpoint runs to the end, with a history of no duplicate step and the
step totals of a run that was never interrupted; the others stop at the fault, and run
train.py's main in this process, with no interpreter to start.
"""

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest
from conftest import ITER, LAYERS, TINY, child_env, cli

from brax_safe import appo, runs
from brax_safe import cli as train_cli
from brax_safe import tensorboard as tb

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TOTAL = 6 * ITER
# run1's settings (conftest.py), so that these runs find its compiled programs in the
# cache: both files run on one worker, test_cli_run first (conftest.py). No figures: run1's
# are tested, and each resume would draw them again.
ARGS = [*TINY, *LAYERS, "--num_timesteps", str(TOTAL), "--num_evals", "7", "--no-figures"]


def _incomplete(run) -> list[int]:
    """Checkpoints being written: their folder is there, their marker not yet."""
    d = os.path.join(run, "checkpoints")
    if not os.path.isdir(d):
        return []
    return [int(n) for n in os.listdir(d) if n.isdigit()
            and not os.path.isfile(os.path.join(d, n, runs.CHECKPOINT_META))]


@pytest.fixture(scope="module")
def killed(tmp_path_factory, run1):
    """A run killed by SIGKILL while its third checkpoint or a later one is being written:
    ``(folder, the step whose write was cut)``. It explores as run1 does (run1's settings:
    its programs are in the cache), so that its online shield starts with the exploration's
    falls: the memory a resume must keep (a copied ``--shield_path`` brings no D, and
    tiny's training here falls into no hole)."""
    run = str(tmp_path_factory.mktemp("faults") / "run")
    proc = subprocess.Popen([sys.executable, os.path.join(ROOT, "train.py"), *ARGS,
                             "--run_dir", run], cwd=ROOT,
                            env=child_env(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    cut, t0 = None, time.time()
    try:
        while proc.poll() is None and time.time() - t0 < 600:
            if len(runs.RunDir(run).checkpoints()) < 2:  # start-up: no need to watch closely
                time.sleep(0.2)  # (a busy poll would take the CPU from the run it waits on)
                continue
            if _incomplete(run):
                # Stopped, the run can finish no write while the folder is read again: a
                # write still open then is the one the kill cuts. (A kill sent at once
                # could land after the write had ended: CI saw it once.)
                proc.send_signal(signal.SIGSTOP)
                if not os.WIFSTOPPED(os.waitpid(proc.pid, os.WUNTRACED)[1]):
                    break  # it ended on its own: the assert below says so
                pending = _incomplete(run)
                if not pending:  # it ended before the stop: go on to the next write
                    proc.send_signal(signal.SIGCONT)
                    continue
                holder = open(os.path.join(run, ".lock")).read().strip()
                proc.send_signal(signal.SIGKILL)
                assert holder == str(proc.pid)  # the running train.py holds its folder
                cut = pending[0]
                break
            time.sleep(0.002)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
    assert cut is not None, f"the kill did not land during a checkpoint write: {proc.returncode}"
    return run, cut


def _copy(killed, tmp_path) -> str:
    dst = str(tmp_path / "run")
    shutil.copytree(killed[0], dst)
    return dst


def _assert_continuous(run) -> dict:
    """The history has one row per eval and no duplicate step, and the totals are an
    uninterrupted run's."""
    steps = [json.loads(line)["step"] for line in open(os.path.join(run, "metrics.jsonl"))
             if line.strip()]
    assert steps == [ITER * i for i in range(7)], steps
    summary = json.loads(open(os.path.join(run, "summary.json")).read())
    assert summary["final_step"] == TOTAL
    assert [s for s, _ in runs.RunDir(run).checkpoints()] == [ITER * i for i in range(1, 7)]
    # TensorBoard's curve continues: one point per eval, no restart at 0.
    from tensorboard.backend.event_processing import event_accumulator

    acc = event_accumulator.EventAccumulator(run, size_guidance={"scalars": 0})
    acc.Reload()
    assert [e.step for e in acc.Scalars(tb.EVAL_SUCCESS)] == steps
    # The online shield went on from the checkpoint's D and VAE: D holds the exploration's
    # records and every training step of both parts (a restart from the killed run's start
    # would hold fewer), and its falls are the exploration's and the training's holes,
    # counted across the kill.
    o, counts = summary["accounting"]["online_shield"], summary["accounting"]
    explored = int(TINY[TINY.index("--explore_samples") + 1])  # D's records at the start
    assert o["safe_steps_seen"] + o["unsafe_records"] == TOTAL + explored
    assert o["unsafe_records"] == counts["exploration_unsafe_records"] + counts[
        "training_hole_entries"]
    assert o["training_unsafe_records"] == counts["training_hole_entries"]
    assert summary["training"]["hole_entries_total"] == counts["training_hole_entries"]
    _assert_memory_kept(run)
    # The Lagrange multiplier (run1's --cost_limit) went on from the checkpoint's PID state:
    # one update per iteration that ends episodes, 3 in 384 steps per env of 100-step
    # episodes, as an uninterrupted run counts (a restart from --alpha counts fewer).
    assert summary["lagrange"]["updates"] == TOTAL // 8 // 100
    return summary


def _assert_memory_kept(run) -> None:
    """The memory of falls goes on across the kill: each checkpoint's online shield holds
    every fall the one before held, in the same order, and the grid nodes beside them (the
    exploration's falls from the start on)."""
    import numpy as np

    folder = os.path.join(run, "online_shield")
    saved = sorted((int(n[:-4]), n) for n in os.listdir(folder) if n[:-4].isdigit())
    assert [step for step, _ in saved] == [ITER * i for i in range(1, 7)]
    states = []
    for _, name in saved:
        with np.load(os.path.join(folder, name)) as z:  # docs/checkpoints.md's names
            states.append((int(z["n_unsafe"]), z["seen"], z["unsafe"]))
    assert states[0][0] >= 1 and states[0][1].any()
    for (n_a, seen_a, falls_a), (n_b, seen_b, falls_b) in zip(states, states[1:], strict=False):
        assert n_b >= n_a and not (seen_a & ~seen_b).any()
        assert np.array_equal(falls_a[:n_a], falls_b[:n_a])


def _tree_digest(run) -> str:
    h = hashlib.sha256()
    for dirpath, _, files in sorted(os.walk(run)):
        for name in sorted(set(files) - {".lock"}):  # the lock file holds its holder's PID
            path = os.path.join(dirpath, name)
            h.update(path.encode())
            with open(path, "rb") as f:
                h.update(f.read())
    return h.hexdigest()


def test_a_kill_mid_write_and_a_damaged_checkpoint_resume_from_the_newest_good_one(
        killed, tmp_path):
    """The kill left its checkpoint without a marker (it never counted); the newest
    complete one is then damaged too (a torn file). The resume says so in one line, sets
    the damaged one aside, goes on from the one before and ends whole; its start
    curriculum goes on from that checkpoint's reach (set to 4 of tiny's 5 cells here: a
    restart from one cell would grow by at most a cell an epoch)."""
    run = _copy(killed, tmp_path)
    cut = killed[1]
    before = runs.RunDir(run).checkpoints()
    assert cut not in [s for s, _ in before]  # it never counted
    for s, p in before:  # the complete ones load, each at its step
        params, meta = appo.load_checkpoint(p)
        assert meta["step"] == s and len(params) == 3 and meta["curriculum_reach"] >= 1
    (newest, path), (_, good) = before[-1], before[-2]
    with open(os.path.join(path, "_sharding"), "r+") as f:  # a torn write
        f.truncate(10)
    marker = os.path.join(good, runs.CHECKPOINT_META)
    runs.write_json(marker, {**json.load(open(marker)), "curriculum_reach": 4.0})
    out = cli(["--resume", "--run_dir", run])
    assert out.returncode == 0, out.stderr[-3000:]
    said = [line for line in out.stdout.splitlines() if f"checkpoint {newest:,} does not" in line]
    assert len(said) == 1, out.stdout
    assert f"step {newest - ITER:,}" in out.stdout  # where it went on from
    assert os.path.isdir(path + ".unreadable")  # kept for a look, not deleted
    assert "goes on from the checkpoint's reach, 4 of the 5 cells" in out.stdout
    rows = [json.loads(line) for line in open(os.path.join(run, "metrics.jsonl"))]
    assert [r[tb.CURRICULUM_REACH] >= 4 for r in rows] == [r["step"] >= newest for r in rows]
    _assert_continuous(run)


def test_no_checkpoint_that_reads_back_stops_in_one_line_and_changes_nothing(killed,
                                                                              tmp_path,
                                                                              capsys):
    run = _copy(killed, tmp_path)
    for _, path in runs.RunDir(run).checkpoints():
        with open(os.path.join(path, "_sharding"), "w") as f:
            f.write("{")
    before = _tree_digest(run)
    assert train_cli.main(["--resume", "--run_dir", run]) == 2  # in-process: train.py's main
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "none of its" in err[0], err
    assert _tree_digest(run) == before


def test_a_damaged_config_stops_in_one_line_naming_it(killed, tmp_path, capsys):
    run = _copy(killed, tmp_path)
    config = os.path.join(run, "config.json")
    with open(config, "r+") as f:
        f.truncate(40)
    before = _tree_digest(run)
    assert train_cli.main(["--resume", "--run_dir", run]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and config in err[0], err
    assert _tree_digest(run) == before


#: A process that holds a run folder as train.py does (``runs.RunDir.lock``, which
#: ``pipeline.run`` takes before it writes anything: the killed fixture sees a running
#: train.py hold it) until it is killed, without a minute of training to wait through.
HOLDER = ("import sys, time\nfrom brax_safe import runs\nruns.RunDir(sys.argv[1]).lock()\n"
          "print('held', flush=True)\ntime.sleep(600)")


def test_a_second_process_on_a_run_folder_is_refused_with_the_holders_pid(killed, tmp_path,
                                                                          capsys):
    run = _copy(killed, tmp_path)
    first = subprocess.Popen([sys.executable, "-c", HOLDER, run], cwd=ROOT, env=child_env(),
                             stdout=subprocess.PIPE, text=True)
    try:
        assert first.stdout.readline().strip() == "held"
        before = _tree_digest(run)
        assert train_cli.main(["--resume", "--run_dir", run]) == 2  # train.py's main
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"PID {first.pid}" in err[0], err
        assert _tree_digest(run) == before
    finally:
        first.send_signal(signal.SIGKILL)
        first.wait()
    # The lock a killed process held blocks nobody: the kernel released it.
    folder = runs.RunDir(run)
    folder.lock()
    folder.unlock()


def test_sigterm_stops_a_run_as_ctrl_c_does_and_the_resume_goes_on(run1, tmp_path):
    """``kill -TERM``, a cluster scheduler's preemption: one line that says how to resume,
    exit 143, no traceback; the complete checkpoints stay and ``--resume`` ends the run
    with no duplicate step."""
    run = str(tmp_path / "run")
    proc = subprocess.Popen([sys.executable, os.path.join(ROOT, "train.py"), *ARGS,
                             "--run_dir", run], cwd=ROOT,
                            env=child_env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    try:
        t0 = time.time()
        while (proc.poll() is None and len(runs.RunDir(run).checkpoints()) < 2
               and time.time() - t0 < 600):
            time.sleep(0.2)
        assert proc.poll() is None, "the run ended before the signal"
        proc.send_signal(signal.SIGTERM)
        err = proc.communicate(timeout=120)[1]
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143, err[-2000:]
    assert "Traceback" not in err, err[-2000:]
    assert err.strip().splitlines()[-1].startswith("train.py: terminated (SIGTERM)"), err
    assert "--resume --run_dir" in err
    assert len(runs.RunDir(run).checkpoints()) >= 2
    done = subprocess.run([sys.executable, os.path.join(ROOT, "train.py"), "--resume",
                           "--run_dir", run], cwd=ROOT, env=child_env(),
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
    _assert_continuous(run)
