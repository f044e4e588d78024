"""Training over 2 simulated CPU devices: replicated parameters, all envs counted.

JAX fixes its device count at start-up, so this runs in a subprocess with
``XLA_FLAGS=--xla_force_host_platform_device_count=2``.
"""

import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

SCRIPT = r'''
import json, sys, tempfile
import jax, numpy as np
import brax_safe, envs
from brax_safe import appo, cli, shaping
from brax_safe.config import DEFAULTS, resolve
from brax.training.agents.ppo import train as ppo_train

assert jax.local_device_count() == 2, jax.devices()
env = envs.PointMazeHoles("tiny", episode_length=16)
cfg = resolve(DEFAULTS.replace(num_timesteps=512, num_envs=8, episode_length=16, batch_size=16,
                               num_minibatches=4, unroll_length=8, num_updates_per_batch=1,
                               num_evals=2, num_eval_envs=4), "cpu").ppo
seen = []
base = ppo_train._unpmap
def spy(v):  # what Brax unreplicates: every device's copy, before it takes the first
    seen.append([[np.asarray(s.data) for s in leaf.addressable_shards]
                 for leaf in jax.tree_util.tree_leaves(v)])
    return base(v)
ppo_train._unpmap = spy

res = appo.train(env, shaping.oracle_hook(env.maze), 0.1, cfg)
last = seen[-1]
identical = all(len(shards) == 2 and np.array_equal(shards[0], shards[1]) for shards in last)
moved = any(not np.array_equal(a[0], b[0]) for a, b in zip(seen[0], last))
try:
    cli.main(["--maze", "tiny", "--num_envs", "1", "--batch_size", "16", "--num_minibatches",
              "4", "--num_devices", "2", "--run_dir", tempfile.mkdtemp() + "/x"])
except SystemExit:
    pass
print(json.dumps({"identical": identical, "moved": moved, "episodes": res.totals.episodes,
                  "final_step": res.final_step}))
'''


def test_two_devices_hold_identical_params_and_count_every_env(capfd):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu", PYTHONPATH=ROOT)
    out = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True,
                         cwd=ROOT, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["identical"], "the two devices' parameters differ after training"
    assert res["moved"], "training did not change the parameters"
    assert res["final_step"] == 512
    # 512 steps over 8 envs = 64 steps per env = 4 episodes of 16 steps per env,
    # on both devices: 32 finished episodes (more if some reached the goal early).
    # Counting one device only would give 16.
    assert res["episodes"] >= 32
    # num_envs that does not split over the devices is refused in one line.
    assert "must split evenly over the 2 devices" in out.stderr
