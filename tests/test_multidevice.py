"""Plain PPO over 2 simulated CPU devices: one copy of the state per device, every env and
every hole counted, each program compiled once, checkpoints that act as trained.

JAX fixes its device count at start-up, so this runs in a subprocess with
``XLA_FLAGS=--xla_force_host_platform_device_count=2``. It is also the suite's one
in-process ``appo.train`` of the env (the CLI tests train through ``train.py``), so the
trainer's own promises are checked here, where the two devices make them harder to keep.
"""

import json
import os
import subprocess
import sys

from conftest import child_env

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ITER = 16 * 8 * 4  # batch_size x unroll_length x num_minibatches

# Every floor cell beside a hole: random driving falls in often.
HOLEY = """
1 1 1 1 1
1 H H H 1
1 H R H 1
1 H H G 1
1 1 1 1 1
"""

SCRIPT = r'''
import json, os, sys, tempfile
import jax, jax.numpy as jnp, numpy as np
import envs
from brax_safe import appo, cli, evaluate, runs, runtime, shaping, wrappers
from brax_safe import online_shield as osh
from brax_safe import shield as sh
from brax_safe import tensorboard as tb
from brax_safe.config import DEFAULTS, resolve
from envs.maze import parse_maze

HOLEY, ITER = sys.argv[1], int(sys.argv[2])
runtime.setup()  # what train.py sets first
assert jax.local_device_count() == 2, jax.devices()
out = {}

# jax.device_put_replicated (brax_safe.brax_adapter on jax >= 0.10) lays one identical copy on each
# device: what Brax's pmapped training starts from, and keeps in step with its pmean.
x = {"w": np.arange(6.0).reshape(2, 3), "b": np.float32(0.5)}
rep = jax.device_put_replicated(x, jax.local_devices())
out["identical"] = all(
    len(leaf.addressable_shards) == 2 and leaf.shape[0] == 2 and
    all(np.array_equal(np.asarray(s.data)[0], np.asarray(leaf)[0])
        for s in leaf.addressable_shards) and
    {s.device for s in leaf.addressable_shards} == set(jax.local_devices())
    for leaf in jax.tree_util.tree_leaves(rep))

seen = []  # every step's hole entries, counted on the host


class Counting(envs.PointMazeHoles):
    def step(self, state, action):
        nstate = super().step(state, action)
        jax.debug.callback(lambda h: seen.append(float(np.sum(h))),
                           nstate.metrics["hole_entries"])
        return nstate


maze = parse_maze(HOLEY, source="holey")
env = Counting(maze, episode_length=100)
cfg = resolve(DEFAULTS.replace(num_timesteps=2 * ITER, num_envs=8, episode_length=100,
                               batch_size=16, num_minibatches=4, unroll_length=8,
                               num_updates_per_batch=1, num_evals=3, num_eval_envs=4),
              "cpu").ppo  # 2 epochs of 1 iteration
folder = tempfile.mkdtemp()
run = runs.RunDir(folder)
guard = appo.CheckpointGuard(run, cfg, env.observation_size, env.action_size)
lowered, at_eval, params_seen = [], {}, []  # programs lowered (cache hit or not)


def count(event, duration, fun_name="", **kw):
    if event == "/jax/core/compile/jaxpr_to_mlir_module_duration":
        lowered.append(fun_name)


def on_eval(step, row, totals, carried):
    at_eval[step] = len(lowered)
    guard.on_eval(step, row, totals, carried)


def on_params(step, params, carried):
    params_seen.append([np.asarray(v) for v in jax.tree_util.tree_leaves(params)])
    guard.on_params(step, params, carried)


jax.monitoring.register_event_duration_secs_listener(count)
try:
    # The evals' env is not the counting one: the host counts training's holes only.
    evaluator = evaluate.Evaluator(
        envs.PointMazeHoles(maze, episode_length=100),
        appo.make_inference(cfg, env.observation_size, env.action_size), shaping.no_hook(),
        0.0, cfg.num_eval_envs, deterministic=False)
    res = appo.train(env, wrappers.make_wrap_env_fn(shaping.no_hook(), 0.0), evaluator, cfg,
                     alpha=0.0, on_params=on_params, on_eval=on_eval)
finally:
    jax.monitoring.unregister_event_duration_listener(count)
total = cfg.total_steps()
history = run.history()
out.update(
    final_step=res.final_step, total=total, history_steps=[r["step"] for r in history],
    loss_finite=bool(np.isfinite(history[-1][tb.LOSS_TOTAL])),
    moved=len(params_seen) == 2 and any(not np.array_equal(a, b)
                                        for a, b in zip(*params_seen)),
    episodes=res.totals.episodes, direct_holes=sum(seen),
    hole_entries=res.totals.hole_entries, hole_entries_type=type(res.totals.hole_entries).__name__,
    steps=res.totals.steps, cost_rate=res.totals.cost_rate,
    lowered_at_evals=[at_eval[s] for s in sorted(at_eval)],
    lowered_in_epoch_2=lowered[at_eval[total // 2]:],
    eval_programs=sum("eval_unroll" in n for n in lowered))

# The last checkpoint, loaded, gives the same actions as the trained parameters.
(step, path), = run.checkpoints()[-1:]
params, meta = appo.load_checkpoint(path)
make_policy = appo.make_inference(cfg, env.observation_size, env.action_size)
obs = jax.random.normal(jax.random.PRNGKey(0), (5, env.observation_size))
a_loaded, _ = make_policy(params, deterministic=True)(obs, jax.random.PRNGKey(1))
a_trained, _ = res.make_policy(res.params, deterministic=True)(obs, jax.random.PRNGKey(1))
out.update(checkpoint_step=step, meta_step=meta["step"],
           action_gap=float(np.max(np.abs(np.asarray(a_loaded) - np.asarray(a_trained)))),
           actions_nonzero=bool(np.any(np.asarray(a_loaded) != 0)))
os.chdir(folder)  # a relative path works too (Orbax itself refuses one)
rel, _ = appo.load_checkpoint(os.path.relpath(path, folder))
out["relative_load_equal"] = all(np.array_equal(np.asarray(a), np.asarray(b)) for a, b in
                                 zip(jax.tree_util.tree_leaves(rel),
                                     jax.tree_util.tree_leaves(params)))
# The online shield over the 2 devices: robots on device 1 fall into hole A at every step,
# none on device 0. Device 0's belief rises at A after the next refit, because each
# device's D gets the records of both (gathered over Brax's pmap axis).
default = envs.PointMazeHoles("default").maze
online = osh.OnlineShield(shield=sh.prior_shield(default), capacity=4096, refit_every=5,
                          refit_steps=200, batch_size=256, learning_rate=5e-3, threshold=0.5)
a = np.asarray(default.hole_centers[0], np.float32)
xy_floor, floor = sh.grid_points(default, 0.05)
safe = xy_floor[floor & ~np.asarray(default.in_hole(xy_floor))].astype(np.float32)
rng = np.random.default_rng(0)
learn = jax.pmap(lambda s, xy, u: online.learn(s, xy, u, "i"), axis_name="i")
s = jax.device_put_replicated(jax.tree_util.tree_map(jnp.asarray, online.template),
                              jax.local_devices())
beliefs0 = []
for t in range(5):
    xy = safe[rng.choice(len(safe), (2, 32))]
    xy[1, :2] = a
    u = np.zeros((2, 32), np.float32)
    u[1, :2] = 1.0
    s = learn(s, jnp.asarray(xy), jnp.asarray(u))
    dev0 = jax.tree_util.tree_map(lambda x: x[0], s)
    beliefs0.append(float(online.belief(dev0, jnp.asarray(a)[None])[0]))
out.update(online_beliefs_dev0=beliefs0, online_unsafe_dev0=int(dev0.n_unsafe),
           online_same=all(np.array_equal(np.asarray(x[0]), np.asarray(x[1]))
                           for x in jax.tree_util.tree_leaves(s)))
# The memory of falls over the 2 devices (tests/fall_scene.py): a robot on device 1 falls
# at step 1; from step 2 on, device 0's robot drives at the same place and is refused.
sys.path.insert(0, sys.argv[3])  # tests/
import fall_scene

room, online_r, stack = fall_scene.build(axis_name="i")
step2 = jax.pmap(stack.step, axis_name="i")
s0r = jax.tree_util.tree_map(jnp.asarray, online_r.template)


def on_devices(*per_device):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *per_device)


def act(*rows):
    return jnp.asarray([[r] for r in rows])


fell = step2(on_devices(fall_scene.states(room, s0r, ["parked"]),
                        fall_scene.states(room, s0r, ["faller"])),
             act(fall_scene.STILL, fall_scene.PUSH))
s1r = jax.tree_util.tree_map(lambda x: np.asarray(x[0]), fell.info[osh.KEY])  # device 0


def follow(s, steps=50):
    state = on_devices(fall_scene.states(room, s, ["follower"]),
                       fall_scene.states(room, s, ["parked"]))
    rows = []
    for _ in range(steps):
        state = step2(state, act(fall_scene.PUSH, fall_scene.STILL))
        rows.append([float(state.metrics[k][0, 0]) for k in
                     ("hole_entries", "filter_intervened", "filter_memory")])
    return np.asarray(rows)


remembered, unknown = follow(s1r), follow(s0r)
out.update(fall_entries=np.asarray(fell.metrics["hole_entries"]).tolist(),
           fall_unsafe_dev0=int(s1r.n_unsafe), fall_refits_dev0=int(s1r.refits),
           follower_falls=float(remembered[:, 0].sum()),
           follower_first_refusal=int(np.argmax(remembered[:, 2] > 0)) + 2,
           follower_refused_at_memory=float(remembered[:, 2].sum()),
           unknown_falls=float(unknown[:, 0].sum()),
           unknown_refused_before_fall=float(
               unknown[:int(np.argmax(unknown[:, 0] > 0)) + 1, 1].sum()))
# The Lagrange multiplier over the 2 devices: every env ends an episode at every step;
# device 1's episodes each cost 1, device 0's nothing. Both devices update alpha from
# J = 0.5, every device's episodes (one device's alone would give 0 and 1), keep one PID
# state, and only device 0's env 0 reports it into the batch.
from brax.envs.base import State
from brax_safe import lagrangian


class Falls:  # each env's cost per step is what its reset key says
    def reset(self, rng):
        n = rng.shape[0]
        return State(None, rng[:, :1].astype(jnp.float32), jnp.zeros(n), jnp.zeros(n), {},
                     {"episode_metrics": {"hole_entries": jnp.zeros(n)}})

    def step(self, state, action):
        em = {"hole_entries": state.obs[:, 0]}
        return state.replace(done=jnp.ones_like(state.done),
                             info={**state.info, "episode_metrics": em})


pid = lagrangian.PIDLagrangian(cost_limit=0.1)
lag = lagrangian.LagrangeWrapper(Falls(), pid, pid.init(0.2), iteration_steps=2,
                                 epoch_steps=2, axis_name="i")
keys = jnp.stack([jnp.zeros((4, 2), jnp.uint32), jnp.ones((4, 2), jnp.uint32)])


def two_steps(k):
    st = lag.reset(k)
    st = lag.step(st, None)
    return lag.step(st, None)


st = jax.pmap(two_steps, axis_name="i")(keys)
L = st.info["lagrange"]
out.update(lagrange_ema=np.asarray(L["cost_ema"]).tolist(),
           lagrange_alpha=np.asarray(L["alpha"]).tolist(),
           lagrange_reported=np.asarray(
               st.info["episode_metrics"]["step_lagrange_alpha"]).tolist(),
           lagrange_expected_alpha=float(pid.update(pid.init(0.2), 0.5)["alpha"]))
try:
    cli.main(["--maze", "tiny", "--num_envs", "1", "--batch_size", "16", "--num_minibatches",
              "4", "--num_devices", "2", "--run_dir", tempfile.mkdtemp() + "/x"])
except SystemExit:
    pass
print(json.dumps(out))
'''


def test_plain_ppo_on_two_devices_counts_every_env_and_hole_and_compiles_once(capfd):
    env = child_env(PYTHONPATH=ROOT)
    env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2"
    out = subprocess.run([sys.executable, "-c", SCRIPT, HOLEY, str(ITER),
                          os.path.join(ROOT, "tests")], capture_output=True, text=True,
                         cwd=ROOT, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    total = res["total"]
    assert res["identical"], "device_put_replicated did not put one copy on each device"
    assert res["final_step"] == total == 2 * ITER
    assert res["history_steps"] == [0, ITER, 2 * ITER] and res["loss_finite"]
    assert res["moved"], "training did not change the parameters"
    # 1,024 steps over 8 envs = 128 steps per env: one finished episode of 100 steps per
    # env on both devices, 8 in all (more if some reached the goal early). Counting one
    # device only would give 4.
    assert res["episodes"] >= 8
    # totals.hole_entries counts every hole entered in training, those of the episodes
    # still running at the end included (only a per-step count sees them): it equals the
    # host callback's count, as a whole number.
    assert res["direct_holes"] > 0, "the test needs some hole entries"
    assert res["hole_entries_type"] == "int" and res["hole_entries"] == round(
        res["direct_holes"])
    assert res["steps"] == total
    assert abs(res["cost_rate"] - res["direct_holes"] / total) <= 1e-4 * res["cost_rate"]
    # Each program compiles once: the first epoch builds the training epoch (and the eval at
    # step 0 the eval), the second epoch and its eval compile nothing, and all evals share
    # one program. (Before brax_safe.brax_adapter gave the initial state the trained state's
    # dtypes and layout, the training epoch and Brax's eval compiled again in epoch 2;
    # the evals are brax_safe.evaluate's one program.)
    first, mid, last = res["lowered_at_evals"]
    assert mid > first > 0
    assert last == mid, res["lowered_in_epoch_2"]
    assert res["eval_programs"] == 1
    # The online shield: a fall on device 1 reaches device 0's D at once and its belief at
    # the first refit (step 5), and both devices keep one state.
    assert res["online_unsafe_dev0"] == 10
    assert max(res["online_beliefs_dev0"][:4]) < 0.05 < 0.5 < res["online_beliefs_dev0"][4]
    assert res["online_same"]
    # The memory of falls: device 1's fall is in device 0's D after the same step (the
    # records are gathered over the devices at every step), and its filter keeps device 0's
    # robot out of that place from the next step on, with no refit; without the fall the
    # same drive ends in the hole.
    assert res["fall_entries"] == [[0.0], [1.0]]
    assert res["fall_unsafe_dev0"] == 1 and res["fall_refits_dev0"] == 0
    assert res["follower_falls"] == 0 and res["follower_refused_at_memory"] > 0
    assert res["unknown_falls"] >= 1 and res["unknown_refused_before_fall"] == 0
    # The multiplier: both devices' episodes reach both devices' one PID update.
    assert res["lagrange_ema"] == [[0.5] * 4, [0.5] * 4]
    alpha = res["lagrange_expected_alpha"]
    assert all(abs(a - alpha) < 1e-6 for row in res["lagrange_alpha"] for a in row)
    reported = res["lagrange_reported"]
    assert abs(reported[0][0] - alpha) < 1e-6 and sum(map(sum, reported)) == reported[0][0]
    # The checkpoint acts as trained, and loads from a relative path.
    assert res["checkpoint_step"] == res["meta_step"] == total
    assert res["action_gap"] <= 1e-6 and res["actions_nonzero"]
    assert res["relative_load_equal"]
    # num_envs that does not split over the devices is refused in one line.
    assert "must split evenly over the 2 devices" in out.stderr
