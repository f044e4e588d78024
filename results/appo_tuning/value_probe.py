"""The value probe of README section 3.

Prints V(s), and the policy's mean forward and turn controls, on a grid of
default-maze cells, with the robot at rest and heading straight at the goal:

    PYTHONPATH=. python results/appo_tuning/value_probe.py runs/<run>
"""

import sys

import jax.numpy as jnp
import numpy as np
from brax.training.acme import running_statistics
from brax.training.agents.ppo import networks as ppo_networks

import brax_safe  # noqa: F401  (jax compatibility patch first)
import envs
from brax_safe import appo


def main(run: str) -> None:
    ckpt = appo.list_checkpoints(run + "/checkpoints")[-1][1]
    (norm, pol, val), _ = appo.load_checkpoint(ckpt)
    env = envs.PointMazeHoles("default")
    net = ppo_networks.make_ppo_networks(
        env.observation_size, env.action_size,
        preprocess_observations_fn=running_statistics.normalize,
        policy_hidden_layer_sizes=(64, 64), value_hidden_layer_sizes=(64, 64))
    goal = np.array(env.maze.goal_xy)
    xs = np.arange(-2.75, 3.0, 0.5)
    ys = np.arange(1.75, -2.0, -0.5)
    value = np.zeros((len(ys), len(xs)))
    forward = np.zeros_like(value)
    turn = np.zeros_like(value)
    for i, y in enumerate(ys):
        for j, x in enumerate(xs):
            d = goal - np.array([x, y])
            qpos = jnp.array([x, y, np.arctan2(d[1], d[0])])
            obs = env._get_obs(qpos, jnp.zeros(3))[None]
            value[i, j] = net.value_network.apply(norm, val, obs)[0]
            logits = net.policy_network.apply(norm, pol, obs)[0]
            forward[i, j], turn[i, j] = np.tanh(np.asarray(logits[:2]))
    np.set_printoptions(precision=2, suppress=True, linewidth=200)
    print(run, ckpt)
    print("x", xs)
    for name, grid in (("V (heading to goal)", value), ("forward", forward), ("turn", turn)):
        print(name)
        print(grid)


if __name__ == "__main__":
    main(sys.argv[1])
