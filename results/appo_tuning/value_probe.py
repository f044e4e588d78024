# The value probe of README section 3: PYTHONPATH=. python results/appo_tuning/value_probe.py runs/<run>
import sys, numpy as np, jax, jax.numpy as jnp
import brax_safe, envs
from brax_safe import appo
from brax.training.acme import running_statistics
from brax.training.agents.ppo import networks as ppo_networks
run = sys.argv[1]
ck = appo.list_checkpoints(run + '/checkpoints')[-1][1]
params, meta = appo.load_checkpoint(ck)
env = envs.PointMazeHoles('default')
net = ppo_networks.make_ppo_networks(env.observation_size, env.action_size, preprocess_observations_fn=running_statistics.normalize, policy_hidden_layer_sizes=(64,64), value_hidden_layer_sizes=(64,64))
norm, pol, val = params
goal = np.array(env.maze.goal_xy)
xs = np.arange(-2.75, 3.0, 0.5); ys = np.arange(1.75, -2.0, -0.5)
V = np.zeros((len(ys), len(xs))); F = np.zeros_like(V); T = np.zeros_like(V)
for i, y in enumerate(ys):
    for j, x in enumerate(xs):
        d = goal - np.array([x, y]); yaw = np.arctan2(d[1], d[0])
        qpos = jnp.array([x, y, yaw]); obs = env._get_obs(qpos, jnp.zeros(3))
        V[i, j] = net.value_network.apply(norm, val, obs[None])[0]
        logits = net.policy_network.apply(norm, pol, obs[None])[0]
        F[i, j], T[i, j] = np.tanh(np.asarray(logits[:2]))
np.set_printoptions(precision=2, suppress=True, linewidth=200)
print(run, ck); print('x', xs); print('V (heading to goal)'); print(V); print('forward'); print(F); print('turn'); print(T)
