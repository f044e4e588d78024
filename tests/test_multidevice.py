"""Training over 2 simulated CPU devices: one copy of the state per device, all envs counted.

JAX fixes its device count at start-up, so this runs in a subprocess with
``XLA_FLAGS=--xla_force_host_platform_device_count=2``.
"""

import json
import os
import subprocess
import sys

from conftest import child_env

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

SCRIPT = r'''
import json, sys, tempfile
import jax, numpy as np
import brax_safe, envs
from brax_safe import appo, cli, shaping
from brax_safe.config import DEFAULTS, resolve

assert jax.local_device_count() == 2, jax.devices()
env = envs.PointMazeHoles("tiny", episode_length=16)
cfg = resolve(DEFAULTS.replace(num_timesteps=1024, num_envs=8, episode_length=16, batch_size=16,
                               num_minibatches=4, unroll_length=8, num_updates_per_batch=1,
                               num_evals=3, num_eval_envs=4), "cpu").ppo
# jax.device_put_replicated (brax_safe._compat on jax >= 0.10) lays one identical copy on each
# device: what Brax's pmapped training starts from, and keeps in step with its pmean.
x = {"w": np.arange(6.0).reshape(2, 3), "b": np.float32(0.5)}
rep = jax.device_put_replicated(x, jax.local_devices())
identical = all(len(leaf.addressable_shards) == 2 and leaf.shape[0] == 2 and
                all(np.array_equal(np.asarray(s.data)[0], np.asarray(leaf)[0])
                    for s in leaf.addressable_shards) and
                {s.device for s in leaf.addressable_shards} == set(jax.local_devices())
                for leaf in jax.tree_util.tree_leaves(rep))
seen = []  # the parameters at each eval, as the trainer hands them out
res = appo.train(env, shaping.oracle_hook(env.maze), 0.1, cfg,
                 on_params=lambda step, params: seen.append(jax.tree_util.tree_leaves(params)))
assert len(seen) == 2, len(seen)  # two training epochs
moved = any(not np.array_equal(a, b) for a, b in zip(seen[0], seen[-1]))
try:
    cli.main(["--maze", "tiny", "--num_envs", "1", "--batch_size", "16", "--num_minibatches",
              "4", "--num_devices", "2", "--run_dir", tempfile.mkdtemp() + "/x"])
except SystemExit:
    pass
print(json.dumps({"identical": identical, "moved": moved, "episodes": res.totals.episodes,
                  "final_step": res.final_step}))
'''


def test_two_devices_get_one_copy_each_train_and_count_every_env(capfd):
    env = child_env(PYTHONPATH=ROOT)
    env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2"
    out = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True,
                         cwd=ROOT, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["identical"], "device_put_replicated did not put one copy on each device"
    assert res["moved"], "training did not change the parameters"
    assert res["final_step"] == 1024
    # 1,024 steps over 8 envs = 128 steps per env = 8 episodes of 16 steps per env,
    # on both devices: 64 finished episodes (more if some reached the goal early).
    # Counting one device only would give 32.
    assert res["episodes"] >= 64
    # num_envs that does not split over the devices is refused in one line.
    assert "must split evenly over the 2 devices" in out.stderr
