"""The benchmark command's table and JSON (tiny sizes; nothing here is timed)."""

import json

from brax_safe.tools import benchmark


def test_benchmark_writes_its_rows_with_device_versions_and_train_flags(tmp_path, capsys):
    out = tmp_path / "bench.json"
    # One row (each runs in its own process, which compiles its own env): the hook's, the
    # env's step through the shaping wrapper.
    assert benchmark.main(["--what", "env_hook", "--num_envs", "4", "--steps", "5",
                           "--maze", "tiny", "--json", str(out), "--timestep", "0.02"]) == 0
    table = capsys.readouterr().out
    assert "device:" in table and "env_hook" in table
    doc = json.loads(out.read_text())
    assert {"jax", "brax", "mujoco"} <= set(doc["versions"])
    assert doc["command"].startswith("python -m brax_safe.tools.benchmark --what env_hook")
    rows = {r["what"]: r for r in doc["rows"]}
    assert set(rows) == {"env_hook"}, doc["rows"]
    for r in rows.values():
        assert "error" not in r, r
        assert r["num_envs"] == 4 and r["steps_per_s"] > 0 and r["compile_s"] >= 0
        # train.py's flags reach every row: one 20 ms substep per step
        assert r["timestep"] == 0.02 and r["n_frames"] == 1


def test_breakdown_splits_a_training_step_by_the_rows_rates():
    rows = [{"what": w, "num_envs": 8, "steps_per_s": 1e6 / us} for w, us in
            [("env", 1.0), ("env_hook", 1.1), ("env_hook_filter", 1.3), ("rollout", 1.6),
             ("appo_filter", 2.5)]]
    (b,) = benchmark.breakdown(rows)
    assert b["physics"] == 1.0 and abs(b["vae_hook"] - 0.1) < 1e-9
    assert abs(b["safety_filter"] - 0.2) < 1e-9 and abs(b["policy_and_wrappers"] - 0.3) < 1e-9
    assert abs(b["learner"] - 0.9) < 1e-9 and b["total_us"] == 2.5
    assert benchmark.breakdown(rows[:2]) == []  # incomplete rows: no breakdown


def test_breakdown_without_appo_filter_takes_the_learner_from_plain_ppo():
    """ppo's step is the env, the policy and wrappers, and the learner; the default's adds
    the hook, the filter and the online shield."""
    rows = [{"what": w, "num_envs": 8, "steps_per_s": 1e6 / us} for w, us in
            [("env", 1.0), ("env_hook", 1.1), ("env_hook_filter", 1.3), ("rollout", 1.6),
             ("ppo", 2.0), ("appo_online", 3.0)]]
    (b,) = benchmark.breakdown(rows)
    assert abs(b["learner"] - 0.7) < 1e-9 and b["total_us"] == 3.0
    assert abs(b["online_shield"] - 0.7) < 1e-9  # 3.0 - (1.0 + 0.1 + 0.2 + 0.3 + 0.7)
    assert b["safety_share"] == round(1 - 2.0 / 3.0, 3)
    assert benchmark.breakdown(rows[:4] + rows[5:]) == []  # no learner row: none


def test_a_bad_train_flag_is_refused_with_exit_2(capsys):
    assert benchmark.main(["--what", "env", "--timestep", "0.03"]) == 2


def test_a_row_process_dies_with_the_benchmark():
    """A ``timeout`` that kills the benchmark kills the row it is running too (else the row
    keeps the GPU's memory and the next benchmark runs out of it)."""
    import os
    import subprocess
    import sys
    import time

    code = ("import subprocess, time; from brax_safe.tools import benchmark as b; "
            "p = subprocess.Popen(b.dying_with_parent(['sleep', '60'])); "
            "print(p.pid, flush=True); time.sleep(60)")
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    row = int(parent.stdout.readline())
    deadline = time.time() + 30
    while time.time() < deadline:  # the row's launcher has asked the kernel and run ``sleep``
        with open(f"/proc/{row}/cmdline", "rb") as f:
            if os.path.basename(f.read().split(b"\0")[0]) == b"sleep":
                break
        time.sleep(0.02)
    parent.kill()
    parent.wait()

    def alive(pid):
        try:
            with open(f"/proc/{pid}/stat") as f:
                return f.read().split(") ")[1][0] != "Z"  # a zombie has died
        except FileNotFoundError:
            return False

    deadline = time.time() + 10
    while alive(row) and time.time() < deadline:
        time.sleep(0.05)
    survived = alive(row)
    if survived:  # the failing case: leave nothing behind
        os.kill(row, 9)
    assert not survived


def test_a_failed_row_names_what_its_process_died_of():
    """jax's note on the frames it hid comes after the exception: the row says the
    exception, not the note (call 36's eval rows on a GPU said only the note)."""
    err = ("Traceback (most recent call last):\n  File \"x.py\", line 1, in <module>\n"
           "jax.errors.JaxRuntimeError: INTERNAL: the reason\n"
           "--------------------\nFor simplicity, JAX has removed its internal frames from "
           "the traceback of the following exception. Set JAX_TRACEBACK_FILTERING=off to "
           "include these.\n")
    assert benchmark.error_line(err) == "jax.errors.JaxRuntimeError: INTERNAL: the reason"
    assert benchmark.error_line("killed\n") == "killed"
    assert benchmark.error_line("") == "no output"
