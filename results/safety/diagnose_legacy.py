"""Why the first safety filter (commit d18fa0f) let robots into holes, even with the ground truth.

Run it from a checkout of that commit (its ``brax_safe.safety_filter`` has
``BeliefMap``, ``PointModel.predict`` and ``FALLBACK_TURNS``, which the
present filter replaced):

    git worktree add /tmp/legacy d18fa0f
    cd /tmp/legacy && python /path/to/results/safety/diagnose_legacy.py \
        --json /path/to/results/safety/diagnose_legacy.json

The adversary of the issue: 256 envs on the default maze, 300 steps, the
proposal turning toward the nearest hole at full thrust with noise, through
the oracle filter at threshold 0.5 and horizon 20. For every hole entry the
decision of the step that entered is recorded: the robot's speed along and
across its heading, which candidate ran (the proposal, or the braking
fallback straight, left or right), the checked path's largest belief, its
speed at its end (at rest or not), and the model's error against MJX over
the 10 steps before the entry. Each entry is then put down to one cause.
"""

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.wrappers import training as brax_training

import envs
from brax_safe.safety_filter import FALLBACK_TURNS, BeliefMap, PointModel, SafetyFilterWrapper


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--envs", type=int, default=256)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--threshold", type=float, default=0.5)
    p.add_argument("--horizon", type=int, default=20)
    p.add_argument("--json", default=None)
    a = p.parse_args()
    env = envs.PointMazeHoles("default")
    model = PointModel.from_mj_model(env.mj_model)
    belief = BeliefMap.oracle(env.maze)
    wrapped = SafetyFilterWrapper(brax_training.VmapWrapper(env), model, belief,
                                  a.threshold, a.horizon)
    holes = jnp.asarray(env.maze.hole_centers)
    n, h = a.envs, a.horizon

    def proposal(q, key):
        d = holes[None] - q[:, None, :2]
        near = d[jnp.arange(n), jnp.argmin(jnp.linalg.norm(d, axis=-1), -1)]
        err = jnp.mod(jnp.arctan2(near[:, 1], near[:, 0]) - q[:, 2] + jnp.pi,
                      2 * jnp.pi) - jnp.pi
        act = jnp.stack([jnp.ones(n), jnp.clip(3.0 * err, -1, 1)], -1)
        return jnp.clip(act + 0.3 * jax.random.normal(key, act.shape), -1, 1)

    def decide(q, v, prop):
        """The old filter's candidates: risks [4], chosen index, the chosen path's end speed."""
        firsts = [prop] + [model.brake(q, v, t) for t in FALLBACK_TURNS]
        turns = [0.0, *FALLBACK_TURNS]
        risks, ends = [], []
        for first, turn in zip(firsts, turns, strict=True):
            risks.append(jnp.max(belief(model.predict(q, v, first, h, turn))))
            qq, vv = model.step(q, v, first)
            for _ in range(h - 1):
                qq, vv = model.step(qq, vv, model.brake(qq, vv, turn))
            ends.append(jnp.linalg.norm(vv[:2]))
        risks, ends = jnp.stack(risks), jnp.stack(ends)
        chosen = jnp.where(risks[0] > a.threshold, 1 + jnp.argmin(risks[1:]), 0)
        return risks, chosen, ends[chosen]

    @jax.jit
    def run(key):
        state = jax.jit(wrapped.reset)(jax.random.split(key, n))
        state = state.replace(pipeline_state=state.pipeline_state)

        def body(s, k):
            q, v = s.pipeline_state.qpos, s.pipeline_state.qvel
            prop = proposal(q, k)
            risks, chosen, end = jax.vmap(decide)(q, v, prop)
            act, _ = wrapped.filter(s, prop)
            pred, _ = jax.vmap(model.step)(q, v, act)
            s2 = wrapped.step(s, prop)
            entered = s2.metrics["hole_entries"]
            err = jnp.linalg.norm(pred[:, :2] - s2.info["xy"], axis=-1)
            heading = jnp.stack([jnp.cos(q[:, 2]), jnp.sin(q[:, 2])], -1)
            along = jnp.sum(heading * v[:, :2], -1)
            across = heading[:, 0] * v[:, 1] - heading[:, 1] * v[:, 0]
            return s2, (entered, along, across, chosen, risks, end, err)

        _, out = jax.lax.scan(body, state, jax.random.split(key, a.steps))
        return out

    entered, along, across, chosen, risks, end, err = map(np.asarray, run(jax.random.PRNGKey(0)))
    names = ["proposal", "brake straight", "brake left", "brake right"]
    rows = []
    for t, i in np.argwhere(entered > 0):
        c = int(chosen[t, i])
        rows.append({"step": int(t), "env": int(i), "along": float(along[t, i]),
                     "across": float(across[t, i]), "candidate": names[c],
                     "checked_risk": float(risks[t, i, c]),
                     "all_candidates_unsafe": bool(risks[t, i, 1:].min() > a.threshold),
                     "path_at_rest_at_end": bool(end[t, i] < 0.05),
                     "end_speed": float(end[t, i]),
                     "model_error_10_steps": float(err[max(0, t - 9):t + 1, i].max())})
    causes = {
        "accepted path grazed the unsafe set (checked belief under the threshold, no "
        "margin)": sum(not r["all_candidates_unsafe"] for r in rows),
        "every braking candidate unsafe (slow creep; brake thrusts -sign(along) = 0 at "
        "zero along-speed)": sum(r["all_candidates_unsafe"] for r in rows),
    }
    summary = {"command": "python results/safety/diagnose_legacy.py (in a checkout of d18fa0f)",
               "settings": vars(a), "entries": len(rows), "causes": causes,
               "entries_with_path_not_at_rest": sum(not r["path_at_rest_at_end"] for r in rows),
               "max_model_error": max((r["model_error_10_steps"] for r in rows), default=None),
               "median_across_speed": float(np.median([abs(r["across"]) for r in rows]))
               if rows else None,
               "by_candidate": {k: sum(r["candidate"] == k for r in rows) for k in names},
               "rows": rows}
    print(json.dumps({k: v for k, v in summary.items() if k != "rows"}, indent=1))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(summary, f, indent=1)


if __name__ == "__main__":
    main()
