"""Which of a run's falls could any filter that learns from falls have prevented?

``python -m brax_safe.tools.fall_audit --json OUT.json -- TRAIN FLAGS`` runs ``train.py``
with TRAIN FLAGS and logs each training step's falls and every env's state before it (a
host callback: a diagnostic, never part of training). Then it sorts the falls by the hole
they entered (the maze's hole map, read here only to sort and judge, never by the run):

- **first**: the hole's first fall, or a fall in the same control step as it: no filter
  that learns from falls knew of the hole yet;
- **forced**: at the step after the hole's first fall, the first step any env's filter
  could know of it, the robot's backup (``PointModel.stop_path``: align, then brake at
  full force; the filter's own way to rest) already ran into the hole's disc: the filter
  could not have kept it out, even had it known the whole hole at once;
- **avoidable**: the rest, which a memory that knew the whole hole from its first fall
  would have kept out.

Holes to learn less the forced falls is what the memory of falls can be judged by
(issue 56; ``results/safe_default/README.md``).
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys

import numpy as np

from brax_safe import tools

#: Points along each backup's stop segment checked against the hole's disc.
SEGMENT_POINTS = 33


def classify(falls, states, hole_centers, hole_radius, stop_path, step_reach=0.1):
    """Each fall as ``first``, ``forced`` or ``avoidable`` (see the module's text).

    Args:
      falls: ``[(step, env, xy)]`` in time order, ``step`` the control step that ended in
        the hole.
      states: ``step -> (qpos [B, 3], qvel [B, 3])`` before that step.
      hole_centers: [K, 2]; hole_radius: the discs' radius, m.
      stop_path: ``(qpos [3], qvel [3]) -> (start [2], direction [2], length, sideways)``.
      step_reach: the farthest a robot moves in one control step, m: a robot farther from
        its fall than that allows was not on its way there when the hole became known (its
        episode began again in between): ``avoidable``.

    Returns:
      ``[{"step", "env", "xy", "hole", "kind", "after_first"}]``.
    """
    centers = np.asarray(hole_centers, np.float64).reshape(-1, 2)
    first_step: dict[int, int] = {}
    out = []
    for step, env, xy in falls:
        hole = int(np.argmin(np.linalg.norm(centers - np.asarray(xy), axis=1)))
        if hole not in first_step:
            first_step[hole] = step
        t0 = first_step[hole]
        kind = "first"
        if step > t0:
            qpos, qvel = states[t0 + 1]
            start, direction, length, sideways = (np.asarray(x, np.float64) for x in
                                                  stop_path(qpos[env], qvel[env]))
            pts = start + np.linspace(0.0, 1.0, SEGMENT_POINTS)[:, None] * length * direction
            into = np.linalg.norm(pts - centers[hole], axis=1) < hole_radius + sideways
            on_its_way = np.linalg.norm(start - np.asarray(xy)) <= (step - t0) * step_reach
            kind = "forced" if into.any() and on_its_way else "avoidable"
        out.append({"step": int(step), "env": int(env), "xy": [float(v) for v in xy],
                    "hole": hole, "kind": kind, "after_first": int(step - t0)})
    return out


def tally(rows) -> dict:
    """Counts by kind, and holes to learn without the forced falls."""
    kinds = [r["kind"] for r in rows]
    n = {k: kinds.count(k) for k in ("first", "forced", "avoidable")}
    return {"falls": len(rows), **n, "without_forced": len(rows) - n["forced"]}


def write(path: str, argv: list[str], train_argv: list[str], steps: int | None,
          rows: list[dict]) -> dict:
    """Writes the audit's JSON (its command, device and versions, :func:`tally`'s counts and
    each fall's row) to ``path``; returns the counts."""
    import jax

    from brax_safe import runs

    counts = tally(rows)
    runs.write_json(path, {
        "command": " ".join([tools.prog("fall_audit"), *(shlex.quote(w) for w in argv)]),
        "device": str(jax.devices()[0]), "versions": runs.versions(), "train": train_argv,
        "steps_audited": steps, **counts, "rows": rows})
    return counts


def main(argv=None) -> int:
    p = tools.Parser("fall_audit", description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=None,
                   help="audit only the first STEPS training steps per env (default: all)")
    p.add_argument("--json", required=True, help="where the falls and their kinds go")
    p.add_argument("train", nargs=argparse.REMAINDER, help="-- then train.py's flags")
    a = p.parse_args(argv)
    train_argv = a.train[1:] if a.train[:1] == ["--"] else a.train
    if a.steps is not None and a.steps < 1:
        return tools.fail("fall_audit", f"--steps must be at least 1, got {a.steps}")
    if os.path.exists(a.json):  # an earlier audit is never written over
        return tools.fail("fall_audit", f"--json {a.json} exists; give another path")
    if not os.path.isdir(os.path.dirname(os.path.abspath(a.json))):
        return tools.fail("fall_audit", f"--json {a.json}: its folder does not exist")

    from brax_safe import runtime

    runtime.before_jax(train_argv)  # as train.py: before anything imports jax
    import jax
    import jax.numpy as jnp

    from brax_safe import cli, safety_filter
    from brax_safe import online_shield as osh

    limit = np.iinfo(np.int32).max if a.steps is None else a.steps
    # Every step's states (float32: 150 MB for 2048 envs over 3,000 steps), keyed by the
    # step: the callbacks need not come in order.
    log: dict = {"states": {}, "falls": [], "env": None}
    original = osh.OnlineShieldWrapper.step

    def record(t, qpos, qvel, xy, fell):
        t, fell = int(t), np.asarray(fell) > 0.5
        log["states"][t] = (np.asarray(qpos, np.float32), np.asarray(qvel, np.float32))
        for i in np.flatnonzero(fell):
            log["falls"].append((t, int(i), np.asarray(xy)[i].tolist()))

    def step(self, state, action):
        ns = original(self, state, action)
        if self.training:
            log["env"] = self.env.unwrapped
            t = state.info[osh.KEY].t
            ps = state.pipeline_state
            jax.lax.cond(t < limit, lambda: jax.debug.callback(
                record, t, ps.qpos[..., :3], ps.qvel[..., :3], ns.info["xy"],
                ns.metrics["hole_entries"]), lambda: None)
        return ns

    osh.OnlineShieldWrapper.step = step
    rc = cli.main(train_argv)
    if rc:
        return rc
    env = log["env"]
    if env is None:  # plain PPO or a frozen shield: no online shield's training steps
        return tools.fail("fall_audit", "the run trained no online shield (--shield online "
                                        "with --shaping vae): it has no falls to audit")
    model = safety_filter.PointModel.from_mj_model(env.mj_model)
    stop = jax.jit(model.stop_path)
    top_speed = model.thrust / model.damping_slide  # where the damping equals full thrust
    rows = classify(sorted(log["falls"]), log["states"], env.maze.hole_centers,
                    env.maze.hole_radius, lambda q, v: stop(jnp.asarray(q), jnp.asarray(v)),
                    step_reach=1.5 * top_speed * model.dt)
    t = write(a.json, sys.argv[1:] if argv is None else argv, train_argv, a.steps, rows)
    span = "the whole run" if a.steps is None else f"the first {a.steps} steps"
    print(f"falls in {span}: {t['falls']} = {t['first']} first + "
          f"{t['forced']} forced + {t['avoidable']} avoidable; without the forced: "
          f"{t['without_forced']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
