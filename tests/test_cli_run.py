"""APPO end to end: the CLI as a user runs it, TensorBoard, checkpoints, resume, bad input.

Runs are tiny (tiny maze, 8 envs, one PPO iteration between evals: ``conftest.TINY``) and
share the persistent compilation cache (tests/conftest.py): run1 (conftest) is the one the
tests here read; a kill -9 and its resume are test_run_faults', from run1's shield; the
PPO-Lagrangian run (the env's cost, the oracle filter) needs no shield and is
test_cli_lagrangian's (its own file, so that pytest-xdist runs it beside these).
"""

import json
import os
import subprocess
import sys
import time

import pytest
from conftest import ITER, LAYERS, TINY, cli

from brax_safe import appo, runs
from brax_safe import tensorboard as tb

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
def test_cli_run_folder_holds_what_the_readme_promises(run1):
    run, out = run1
    for name in ("config.json", "exploration.npz", "shield/config.json", "shield_metrics.json",
                 "shield_heatmap.png", "summary.json", "metrics.jsonl", "trajectories.png",
                 "curve_success.png", "curve_holes.png", "animation.gif"):
        assert (run / name).exists(), name
    assert list(run.glob("events.out.tfevents.*"))
    from PIL import Image

    with Image.open(run / "animation.gif") as gif:  # the final eval's episodes, moving
        assert gif.format == "GIF" and gif.n_frames > 2
    config = json.loads((run / "config.json").read_text())
    shaping = config["config"]["shaping"]
    assert shaping["alpha"] == 0.1 and shaping["shaping"] == "vae"
    assert shaping["cost_form"] == "prob" and shaping["max_cost"] is None  # the form's clip
    assert shaping["cost_limit"] == 0.1
    # --safety_filter auto: APPO's shaping brings the VAE filter, built from the run's shield.
    assert config["config"]["filter"]["safety_filter"] == "vae"
    assert config["config"]["ppo"]["learning_rate_schedule"] == "adaptive_kl"
    assert {"jax", "brax", "mujoco"} <= set(config["versions"])
    summary = json.loads((run / "summary.json").read_text())
    assert summary["final_step"] == 2 * ITER
    for k in ("success_rate", "hole_entries_per_episode", "task_return", "steps_to_goal"):
        assert k in summary["eval"]
    assert "hole_entries_total" in summary["training"]
    lag = summary["lagrange"]  # alpha adapted, from --alpha, never below 0
    assert lag["cost_limit"] == 0.1 and lag["alpha"] >= 0.0 and lag["updates"] > 0
    rows = runs.RunDir(str(run)).history()
    assert rows[-1]["charts/alpha"] == pytest.approx(lag["alpha"])
    assert summary["safety_filter"] == "vae" and 0.0 <= summary["eval"]["filter_rate"] <= 1.0
    assert rows[-1]["training/filter_rate"] is not None
    # The default schedule moves Adam's rate away from --learning_rate, within its bounds.
    rates = [r[tb.LEARNING_RATE] for r in rows[1:]]
    assert all(1e-5 <= r <= 1e-2 for r in rates) and rates != pytest.approx([3e-4] * len(rates))
    assert "success rate" in out.stdout  # the summary table
    acc = summary["accounting"]
    assert acc["exploration_unsafe_records"] > 0  # the shield's exploration fell in holes
    assert acc["holes_to_learn"] == acc["exploration_unsafe_records"] + \
        acc["training_hole_entries"]
    steps = [s for s, _ in runs.RunDir(str(run)).checkpoints()]
    assert steps == [ITER, 2 * ITER]
    # The policy the run hands over: its best periodic eval's checkpoint (within d = 0.1).
    kept = summary["policy"]
    assert kept["policy_checkpoint"] == "best" and kept["final_step"] == 2 * ITER
    assert kept["checkpoint_step"] == runs.kept_step(rows, steps, 0.1)[0]
    assert f"policy: checkpoint {kept['checkpoint_step']:,}" in out.stdout


def test_the_online_shield_records_every_training_step_and_counts_its_falls(run1):
    """The default online shield: D holds the exploration's records and every training step
    of every env (the reservoir is larger than all of them), its falls are the
    exploration's and training's, and it refits once per PPO iteration; metrics.jsonl logs
    D at each eval, and a resume starts from the last checkpoint's D and VAE."""
    import jax
    import numpy as np

    from brax_safe import layers, pipeline
    from brax_safe import shield as sh
    from brax_safe.config import RunConfig

    run, _ = run1
    summary = json.loads((run / "summary.json").read_text())
    acc, steps = summary["accounting"], summary["final_step"]
    o = acc["online_shield"]
    explored = np.load(run / "exploration.npz")["xy"].shape[0]
    assert o["records"] == explored + steps
    assert o["unsafe_records"] == acc["exploration_unsafe_records"] + acc["training_hole_entries"]
    assert acc["exploration_unsafe_records_are"] in ("falls", None)  # walks start on the floor
    assert o["refits"] == steps // ITER  # one per PPO iteration
    rows = runs.RunDir(str(run)).history()
    assert [r[tb.SHIELD_REFITS] for r in rows] == [0, 1, 2]
    assert rows[0][tb.SHIELD_RECORDS] == explored
    assert all(0.0 <= r[tb.SHIELD_AUROC] <= 1.0 for r in rows)
    # What --resume loads is the last checkpoint's D and VAE: the final shield's.
    folder = runs.RunDir(str(run))
    cfg, env = pipeline.prepare(RunConfig.from_json(folder.read_config()["config"]), "cpu")
    restored = appo.restore_newest(folder, online=True, set_aside=False)
    online, state = layers.make_online(env, cfg, folder,
                                       sh.load_shield(folder.shield_dir, env.maze), restored)
    assert online.counts(state)["records"] == rows[-1][tb.SHIELD_RECORDS]
    final = sh.load_shield(folder.online_shield_dir, env.maze)
    for x, y in zip(jax.tree_util.tree_leaves(state.params),
                    jax.tree_util.tree_leaves(final.params), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_the_timeline_says_where_the_time_went(run1):
    """Training's parts (Brax's set-up, its epochs by its own clock, our evals, checkpoints
    and logging) add up to its wall time within 5%, and every stage that compiled lists its
    compilations (the final eval compiles nothing: it runs the periodic evals' program)."""
    run, _ = run1
    summary = json.loads((run / "summary.json").read_text())
    parts, wall = summary["timeline"]["train_parts"], summary["training"]["wall_seconds"]
    measured = sum(v for k, v in parts.items() if k != "unaccounted_s")
    assert measured == pytest.approx(wall, rel=0.05), parts
    assert min(parts.values()) >= 0 and parts["checkpoint_s"] > 0
    compile_ = summary["timeline"]["compile"]
    assert {"setup", "shield", "train"} <= set(compile_["by_stage"])
    assert compile_["by_stage"].get("final_eval", {}).get("programs", 0) == 0
    train = compile_["by_stage"]["train"]
    assert train["programs"] > 0 and 0 < train["compile_s"] < wall
    # The epoch's and the eval's programs are compiled inside Brax's epoch and eval time.
    by = compile_["train_by_program"]
    assert by["epoch"] <= parts["epochs_s"] + parts["brax_setup_s"]
    assert by["eval"] <= parts["evals_s"]
    # The set-up's steps, from the process's start, add up to the set-up's end.
    setup = summary["timeline"]["setup_parts"]
    assert list(setup) == ["imports_s", "flags_s", "devices_s", "env_s", "run_folder_s"]
    assert min(setup.values()) >= 0 and setup["imports_s"] > 0.3  # jax and MJX at least
    assert sum(setup.values()) == pytest.approx(summary["timeline"]["setup_done_s"], abs=0.06)


def test_a_second_run_with_another_seed_compiles_nothing_new(run1, tmp_path):
    """Compile once, run many (brax_safe/__init__): the online shield's D, VAE, belief and
    field are state and arguments of the compiled programs, not constants in them, and no
    program holds a host callback, so the same command with another seed (another
    exploration, another VAE) finds every program of every stage in the persistent
    compilation cache that the first run filled. The final eval runs the periodic evals'
    program: it compiles nothing at all. With --no-figures the folder holds no figure but
    the route check, and the rest as ever."""
    run = tmp_path / "seed1"
    out = cli([*TINY, *LAYERS, "--num_timesteps", str(2 * ITER), "--num_evals", "3",
               "--seed", "1", "--no-figures", "--run_dir", str(run)])
    assert out.returncode == 0, out.stderr[-3000:]
    assert sorted(p.name for p in run.glob("*.png")) == ["route_check.png"]
    assert not list(run.glob("*.gif")) and (run / "metrics.jsonl").exists()
    assert list(run.glob("events.out.tfevents.*")) and runs.RunDir(str(run)).checkpoints()
    stages = json.loads((run / "summary.json").read_text())["timeline"]["compile"]["by_stage"]
    assert stages["shield"]["cache_hits"] > 0 and stages["train"]["cache_hits"] > 0, stages
    assert {k: s["cache_misses"] for k, s in stages.items()} == dict.fromkeys(stages, 0)
    assert stages.get("final_eval", {}).get("programs", 0) == 0, stages


def test_tensorboard_shows_the_documented_keys(run1):
    from tensorboard.backend.event_processing import event_accumulator

    run, _ = run1
    acc = event_accumulator.EventAccumulator(str(run), size_guidance={"images": 0,
                                                                     "scalars": 0})
    acc.Reload()
    scalars = set(acc.Tags()["scalars"])
    expected = {tb.EVAL_TASK_RETURN, tb.EVAL_SHAPED_RETURN, tb.EVAL_COST, tb.EVAL_HOLE_ENTRIES,
                tb.EVAL_SUCCESS, tb.EVAL_LENGTH, tb.EVAL_PENALTY, tb.ALPHA, tb.SPS,
                tb.LOSS_TOTAL, tb.LOSS_POLICY, tb.LOSS_VALUE, tb.LOSS_ENTROPY,
                tb.TRAIN_COST_TOTAL, tb.SHIELD_AUROC, tb.COST_ERROR, tb.LEARNING_RATE}
    assert expected <= scalars, expected - scalars
    assert {tb.IMG_HEATMAP, tb.IMG_TRAJ, tb.IMG_ANIMATION} <= set(acc.Tags()["images"])
    assert acc.Tags()["tensors"]  # the config as text
    assert [e.step for e in acc.Scalars(tb.EVAL_SUCCESS)] == [0, ITER, 2 * ITER]
    # Every key we write is explained (the README's table is made from this).
    assert scalars <= set(tb.SCALAR_KEYS)


def test_the_docs_explain_every_tensorboard_key():
    page = open(os.path.join(ROOT, "docs", "tensorboard.md")).read()
    for key in tb.SCALAR_KEYS:
        assert f"`{key}`" in page, key


def test_eval_only_loads_the_saved_policy(run1):
    """--eval_only of the checkpoint run1 hands over (its summary's) with settings of its
    own (the policy's mode behind the braking backup): a new file that names its settings
    and its checkpoint, beside the earlier evaluation of that checkpoint, which stays as
    it was."""
    run, _ = run1
    kept = json.loads((run / "summary.json").read_text())["policy"]["checkpoint_step"]
    first = run / f"eval-{kept}.json"
    first.write_text('{"an earlier": "evaluation"}')
    before = {p: p.read_bytes() for p in (first, run / "summary.json")}
    out = cli(["--eval_only", "--run_dir", str(run), "--deterministic_eval",
               "--filter_fallback", "backup"])
    assert out.returncode == 0, out.stderr[-3000:]
    assert {p: p.read_bytes() for p in before} == before
    ev = json.loads((run / f"eval-{kept}.2.json").read_text())
    assert ev["step"] == kept and 0.0 <= ev["success_rate"] <= 1.0
    assert ev["settings"]["deterministic_eval"] is True
    assert ev["settings"]["filter_fallback"] == "backup"
    assert ev["settings"]["policy_checkpoint"] == "best" and ev["why"]
    assert (run / f"trajectories_eval-{kept}.2.png").exists()
    # Its numbers are TensorBoard scalars too, in a TensorBoard run of its own.
    from tensorboard.backend.event_processing import event_accumulator

    acc = event_accumulator.EventAccumulator(str(run / "eval_only" / f"eval-{kept}.2"),
                                             size_guidance={"scalars": 0})
    acc.Reload()
    point, = acc.Scalars(tb.EVAL_SUCCESS)
    assert point.step == kept and abs(point.value - ev["success_rate"]) < 1e-6
    first.unlink()  # run1 as it was, for the tests after


def test_the_final_eval_evaluates_an_earlier_kept_checkpoint_with_its_own_shield(
        run1, tmp_path):
    """Where an earlier checkpoint had the best periodic eval, the final eval loads it and
    the online shield's state saved with it (a copy of run1, its history made to say so,
    resumed when complete: only the final eval runs again)."""
    import shutil

    run = tmp_path / "run"
    shutil.copytree(run1[0], run)
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    for r in rows:
        if r["step"]:
            r[tb.EVAL_SUCCESS], r[tb.EVAL_COST] = float(r["step"] == ITER), 0.0
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    out = cli(["--resume", "--run_dir", str(run)])
    assert out.returncode == 0, out.stderr[-3000:]
    assert f"policy: checkpoint {ITER:,} (of {2 * ITER:,} steps" in out.stdout
    summary = json.loads((run / "summary.json").read_text())
    assert summary["policy"]["checkpoint_step"] == ITER
    assert summary["final_step"] == 2 * ITER and "success_rate" in summary["eval"]
    # TensorBoard, read as its UI reads the folder: one point per step on every curve and
    # image, the resume's and the first part's together (a resumed run purges from its
    # checkpoint's step on, and logs the route check at the start only once).
    from tensorboard.backend.event_processing import event_accumulator

    acc = event_accumulator.EventAccumulator(str(run), size_guidance={"scalars": 0,
                                                                       "images": 0})
    acc.Reload()
    for kind, read in (("scalars", acc.Scalars), ("images", acc.Images)):
        for tag in acc.Tags()[kind]:
            steps = [e.step for e in read(tag)]
            assert len(steps) == len(set(steps)), (tag, steps)


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--num_envs", "24"], "must divide batch_size x num_minibatches"),
        (["--alpha", "-1"], "--alpha must be >= 0"),
        (["--shield_path", "/no/such/shield"], "no shield at"),
        (["--maze", "nope"], "unknown maze 'nope'"),
        (["--num_timesteps", "100"], "too small for one PPO iteration"),
        (["--shaping", "magic"], "invalid choice"),
        (["--resume"], "--resume needs --run_dir"),
    ],
)
def test_bad_input_exits_with_one_line_and_writes_nothing(tmp_path, capsys, extra, message):
    """In-process (train.py's main), where a bad flag costs no interpreter start."""
    from brax_safe import cli as train_cli

    run = tmp_path / "never"
    args = [*TINY, "--run_dir", str(run)]
    if extra == ["--resume"]:
        args = ["--resume"]
    assert train_cli.main([*args, *extra]) == 2
    err = capsys.readouterr().err
    assert message in err, err
    assert "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert not run.exists()


def test_shield_for_another_maze_is_refused(run1, tmp_path, capsys):
    from brax_safe import cli as train_cli

    shield_run, _ = run1
    run = tmp_path / "never"
    assert train_cli.main([*TINY, "--maze", "default", "--shield_path", str(shield_run),
                           "--run_dir", str(run)]) == 2  # in-process: train.py's main
    err = capsys.readouterr().err
    assert "trained on maze 'tiny'" in err and len(err.strip().splitlines()) == 1, err
    assert not run.exists()


def test_existing_run_folder_is_never_overwritten(run1, capsys):
    from brax_safe import cli as train_cli

    run, _ = run1
    before = {p: p.stat().st_mtime for p in run.rglob("*") if p.is_file()}
    assert train_cli.main([*TINY, "--run_dir", str(run)]) == 2
    err = capsys.readouterr().err
    assert "already exists" in err and len(err.strip().splitlines()) == 1, err
    after = {p: p.stat().st_mtime for p in run.rglob("*") if p.is_file()}
    assert before == after


def test_tensorboard_serves_the_runs_scalars(run1):
    """``tensorboard --logdir runs`` as the README says: the server starts and its HTTP API
    gives back the eval curve that metrics.jsonl holds."""
    import socket
    import urllib.request

    run, _ = run1
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    tb_bin = os.path.join(os.path.dirname(sys.executable), "tensorboard")
    server = subprocess.Popen([tb_bin, "--logdir", str(run.parent), "--port", str(port),
                               "--host", "127.0.0.1", "--load_fast", "false"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    want = [r["step"] for r in runs.RunDir(str(run)).history()]
    url = (f"http://127.0.0.1:{port}/data/plugin/scalars/scalars?run={run.name}"
           f"&tag={tb.EVAL_SUCCESS.replace('/', '%2F')}")
    got, t0 = None, time.time()
    try:
        while time.time() - t0 < 90:
            try:
                with urllib.request.urlopen(url, timeout=5) as r:
                    got = [int(step) for _, step, _ in json.loads(r.read())]
                if got == want:
                    break
            except OSError:
                pass
            time.sleep(1)
    finally:
        server.terminate()
        server.wait()
    assert got == want, (got, want)


def test_load_policy_acts_as_the_run_evaluated_and_its_filter_keeps_out_of_holes(run1):
    """``brax_safe.load_policy``: the checkpoint the run hands over (its final eval's),
    sampled as the final eval samples it, through the run's safety filter: no hole, and a
    success rate within sampling noise of the run's own final eval."""
    import jax
    import numpy as np

    import brax_safe

    run, _ = run1
    policy, env = brax_safe.load_policy(str(run))  # sampled, as the run's evals were
    n = 16
    reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
    state = reset(jax.random.split(jax.random.PRNGKey(3), n))
    holes, success = np.zeros(n), np.zeros(n)
    import pytest

    with pytest.raises(ValueError, match="pass a fresh key"):
        policy(state)  # a sampled policy with one fixed key would repeat its noise
    for t in range(env.episode_length):
        state = step(state, policy(state, jax.random.PRNGKey(t)))
        holes += np.asarray(state.metrics["hole_entries"])
        success = np.maximum(success, np.asarray(state.metrics["success"]))
    assert holes.sum() == 0
    final = json.loads((run / "summary.json").read_text())["eval"]
    p = final["success_rate"]
    noise = 3 * np.sqrt(max(p * (1 - p), 0.05) * (1 / n + 1 / final["num_episodes"]))
    assert abs(success.mean() - p) <= noise, (success.mean(), p)


def test_render_writes_a_gif_of_the_runs_eval_episodes_and_refuses_bad_input(
        run1, tmp_path, capsys):
    """``python -m brax_safe.tools.render RUN_DIR``: headless, on the CPU; a bad folder or file
    type is one line and exit 2, and writes nothing."""
    from PIL import Image

    from brax_safe.tools import render

    run, _ = run1
    out = tmp_path / "x.gif"
    assert render.main([str(run), "--episodes", "4", "--out", str(out)]) == 0
    assert "4 episodes" in capsys.readouterr().out
    with Image.open(out) as gif:
        assert gif.format == "GIF" and gif.n_frames > 2
    for bad in ([str(tmp_path / "nope")], [str(run), "--out", str(tmp_path / "x.avi")]):
        assert render.main(bad) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("python -m brax_safe.tools.render: error:"), err
    assert not (tmp_path / "x.avi").exists()



def test_a_checkpoint_reads_back_with_plain_orbax_and_numpy_as_docs_say(run1):
    """docs/checkpoints.md's block, run as written on run1's kept checkpoint: its numpy
    policy gives the trainer's own deterministic actions; the online shield's arrays read
    back by name with numpy."""
    import re

    import jax
    import numpy as np

    run, _ = run1
    summary = json.loads((run / "summary.json").read_text())
    step = summary["policy"]["checkpoint_step"]
    page = open(os.path.join(ROOT, "docs", "checkpoints.md")).read()
    block = re.search(r"```python\n(.*?)```", page, re.S).group(1)
    names = {}
    exec(compile(block.replace("runs/<run>/checkpoints/000003276800",
                               str(run / "checkpoints" / f"{step:012d}")),
                 "docs/checkpoints.md", "exec"), names)
    cfg = runs.RunDir(str(run)).run_config().ppo
    params, _ = appo.load_checkpoint(str(run / "checkpoints" / f"{step:012d}"))
    obs = np.random.default_rng(0).normal(size=(16, 9)).astype(np.float32)
    want, _ = appo.make_inference(cfg, 9, 2)(params, deterministic=True)(
        obs, jax.random.PRNGKey(0))
    assert np.max(np.abs(names["act"](obs) - np.asarray(want))) < 1e-5
    with np.load(run / "online_shield" / f"{summary['final_step']}.npz") as z:
        assert {"seen", "unsafe", "n_unsafe", "values"} <= set(z.files)
        n = int(z["n_unsafe"])
        assert n == summary["accounting"]["online_shield"]["unsafe_records"]
        assert z["seen"].dtype == bool and z["seen"].any() == (n > 0)


def test_a_trained_policy_drives_the_gymnasium_env_as_it_drives_the_brax_env(run1):
    """``load_policy(...).for_gym``: run1's policy, through its filter, drives
    ``gymnasium.make``'s env of the run's maze from the env's own observations; each
    episode (seeds 0-2) ends as the same policy driving the Brax env from the same start
    ends it, step for step: the same success, holes and length."""
    import gymnasium
    import jax
    import numpy as np

    import brax_safe
    import brax_safe.gym as bgym

    run, _ = run1
    cfg = runs.RunDir(str(run)).run_config()
    policy, env = brax_safe.load_policy(str(run), deterministic=True)
    gym_env = gymnasium.make(bgym.gymnasium_id("tiny"), episode_length=cfg.ppo.episode_length)
    act = policy.for_gym(gym_env)
    safe = gym_env.unwrapped.safe
    step = jax.jit(jax.vmap(safe.brax_env.step))
    for seed in range(3):
        obs, _ = gym_env.reset(seed=seed)
        state, brax_path = safe.state, []
        for _ in range(cfg.ppo.episode_length):
            state = step(state, policy(state))
            brax_path.append((float(state.metrics["hole_entries"][0]),
                              bool(state.metrics["success"][0])))
            if bool(state.done[0]):
                break
        gym_path, done = [], False
        while not done:
            obs, _, terminated, truncated, info = gym_env.step(act(obs))
            gym_path.append((float(info["cost"]), bool(info["success"])))
            done = terminated or truncated
        assert gym_path == brax_path, seed
    with __import__("pytest").raises(ValueError, match="not the observation the env holds"):
        act(np.zeros_like(obs) + 7.0)
    # docs/gym.md's block as written (run1's folder and maze): what it prints is seed 0's
    # episode, driven above in the Brax env, at the gym env's own time limit.
    import contextlib
    import io
    import re

    page = open(os.path.join(ROOT, "docs", "gym.md")).read()
    code = re.findall(r"```python\n(.*?)```", page, re.S)[2]
    code = code.replace("runs/<run>", str(run)).replace('gymnasium_id("default")',
                                                         'gymnasium_id("tiny")')
    out, names = io.StringIO(), {}
    with contextlib.redirect_stdout(out):
        exec(compile(code, "docs/gym.md", "exec"), names)
    env = names["env"]
    env.reset(seed=0)
    state, holes = env.unwrapped.safe.state, 0.0
    for _ in range(env.unwrapped.safe.episode_length):
        state = step(state, policy(state))
        holes += float(state.metrics["hole_entries"][0])
        if bool(state.done[0]):
            break
    assert out.getvalue().strip() == (f"reached the goal: {bool(state.metrics['success'][0])}"
                                      f" holes: {int(holes)}")
