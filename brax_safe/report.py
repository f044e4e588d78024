"""What a run shows and writes about itself: stdout, JSON, figures and TensorBoard.

The stages (``brax_safe.pipeline``) compute and return data; a
:class:`Reporter`, one per run folder, presents it: the progress bars and
printed tables, ``shield_metrics.json``, ``summary.json`` and
``eval-<step>.json``, the figures, ``metrics.jsonl`` and the TensorBoard
events. :func:`build_summary` assembles ``summary.json`` from the stages'
results; :func:`summary_table` is its printed form.
"""

from __future__ import annotations

import os

import jax
import numpy as np

from brax_safe import curriculum, plots, render, runs, runtime
from brax_safe import shield as sh
from brax_safe import tensorboard as tb
from brax_safe.config import RunConfig
from brax_safe.progress import Progress, table
from brax_safe.timing import CLOCK


def _fmt(x, fmt: str) -> str:
    """A metric for a table; a maze with no holes has no AUROC and no belief in holes."""
    return "- (no holes)" if x is None or x != x else format(x, fmt)


def since_start() -> float:
    """Seconds since the run started (``runtime.before_jax``, else ``brax_safe.runtime``'s
    import): the timeline's clock."""
    return runtime.since_start()


def method_name(cfg: RunConfig) -> str:
    """The progress line's name of the method: APPO or PPO/<shaping>, the multiplier, the
    filter."""
    name = "APPO" if cfg.shaping.shaping == "vae" else f"PPO/{cfg.shaping.shaping}"
    if cfg.shaping.cost_limit is not None:
        name += f"-Lagrangian (d = {cfg.shaping.cost_limit:g})"
    if cfg.filter.safety_filter != "none":
        name += f" + {cfg.filter.safety_filter} filter"
    return name


def figure_title(cfg: RunConfig, res: dict, step: int) -> str:
    """The trajectory figure's title: which of the paper's figures, the setting, the result."""
    sc = cfg.shaping
    fig = {"vae": "Fig. 1: with the probabilistic shield",
           "none": "Fig. 3: without the shield (plain PPO)",
           "cost": "with the env's cost signal",
           "oracle": "with the ground-truth cost (oracle)"}[sc.shaping]
    setting = {"none": "no shaping", "cost": f"env cost, alpha={sc.alpha:g}"}.get(
        sc.shaping, f"{sc.shaping}, {sc.cost_form}, alpha={sc.alpha:g}, clip {sc.clip:g}")
    return (f"{fig}\n{setting}, {cfg.env.reward} reward, step {step:,}: success "
            f"{res['success_rate']:.0%}, {res['hole_entries_per_episode']:.2f} holes/episode")


class Reporter:
    """The run folder's presenter. On resume, the TensorBoard curves continue from the
    checkpoint restored (``resume_step``): events at and after its step are dropped (the
    resumed run logs the later ones again), and the checkpoint's own eval is written again
    from metrics.jsonl, because a kill can land before tensorboardX's worker thread puts it
    on disk (its flush() does not drain the queue). When the killed run did not get to
    write that row either, the resumed run's first eval logs it."""

    def __init__(self, run: runs.RunDir, resume_step: int | None = None,
                 events_dir: str | None = None, figures: bool = True):
        self.run, self.figures = run, figures
        purge, relog = resume_step, None
        if resume_step is not None:
            relog = next((r for r in run.history() if r["step"] == purge), None)
        self.writer = tb.Writer(events_dir or run.path, purge_step=purge)
        if relog is not None:
            self.writer.scalars(purge, tb.scalars_of(relog))
        self.bar: Progress | None = None

    def close(self) -> None:
        self.writer.close()

    # -- setup ---------------------------------------------------------------------------

    def started(self) -> None:
        self.writer.text(tb.TEXT_CONFIG, runs.read_json(self.run.config))
        print(f"run folder: {self.run.path}  "
              f"(tensorboard --logdir {os.path.dirname(self.run.path)})")

    # -- exploration and the shield --------------------------------------------------------

    def progress(self, total: int, name: str, start: int = 0) -> Progress:
        self.bar = Progress(total, name, start=start)
        return self.bar

    def explored(self, data, seconds: float) -> None:
        self.bar.close()
        print(f"explored {len(data):,} steps in {seconds:.1f} s: {data.unsafe.sum():.0f} "
              f"unsafe ({100 * data.unsafe_fraction:.2f}%), saved to exploration.npz")

    def shield_step(self, step: int, m: dict) -> None:
        """``train_shield``'s ``log_fn``."""
        self.bar.update(step, loss=m["loss"], elbo=m["elbo"])
        self.writer.scalars(step, {tb.SHIELD_LOSS: m["loss"], tb.SHIELD_ELBO: m["elbo"],
                                   tb.SHIELD_KL: m["kl"],
                                   tb.SHIELD_POSTERIOR_KL: m["posterior_kl"]})

    def shield_prior(self) -> None:
        print("shield: D starts empty (--explore_samples 0); the online shield learns from "
              "training's own steps")

    def shield_copied(self, path: str) -> None:
        print(f"shield: {path} (copied into the run folder)")

    def shield_measured(self, shield: sh.Shield, cfg: RunConfig, step: int,
                        data=None) -> dict:
        """The shield's quality against the ground truth: ``shield_metrics.json`` (with the
        exploration ``data``'s counts, when given), the heatmap (Fig. 2) and the printed
        table. Returns the metrics."""
        sc = cfg.shaping
        extra = {} if data is None else {
            "explore_seconds": shield.info.get("explore_seconds"), "num_records": len(data),
            "unsafe_fraction": data.unsafe_fraction, "explore_start": data.start,
            "exploration_falls": data.falls}
        metrics, grid = sh.evaluate_shield(shield, num_samples=cfg.shield.metric_samples,
                                           seed=cfg.run.seed)
        metrics.update(command=runs.read_json(self.run.config)["command"],
                       cost_form=sc.cost_form, max_cost=sc.clip,
                       train_seconds=shield.info.get("train_seconds"),
                       maze=shield.maze.source, maze_fingerprint=shield.maze.fingerprint,
                       **extra)
        runs.write_json(self.run.shield_metrics, metrics)
        self.writer.scalars(step, {tb.SHIELD_AUROC: metrics["auroc"],
                                   tb.SHIELD_BRIER: metrics["brier"],
                                   tb.SHIELD_ECE: metrics["ece"]})
        if self.figures:
            cost = np.asarray(sh.cost_from_belief(grid["belief"], sc.cost_form, sc.clip))
            img = plots.plot_shield(
                shield.maze, grid, cost, self.run.shield_heatmap,
                title=f"maze {shield.maze.source}: AUROC {_fmt(metrics['auroc'], '.3f')}, "
                      f"cost = {sc.cost_form}, clip {sc.clip:g}", max_cost=sc.clip)
            self.writer.image(tb.IMG_HEATMAP, img, step)
        self.writer.flush()
        print(table([
            (f"AUROC (MC, K={cfg.shield.metric_samples})", _fmt(metrics["auroc"], ".4f")),
            ("AUROC (posterior mean)", _fmt(metrics["auroc_posterior_mean"], ".4f")),
            ("Brier score", _fmt(metrics["brier"], ".4f")),
            ("calibration error", _fmt(metrics["ece"], ".4f")),
            ("mean belief in holes", _fmt(metrics["belief_in_holes"], ".3f")),
            ("mean belief on floor", _fmt(metrics["belief_on_floor"], ".3f")),
        ], title="shield quality vs ground truth (shield_metrics.json)"))
        return metrics

    # -- training --------------------------------------------------------------------------

    def resuming(self, path: str, step: int) -> None:
        print(f"resuming from checkpoint {path} (step {step:,}): policy, value and "
              f"normaliser restored; Adam moments restart from zero (brax issue 655)")

    def policy_kept(self, kept: int, final: int, why: str) -> None:
        """The checkpoint the final eval evaluates (``--policy_checkpoint``)."""
        where = "the final one" if kept == final else f"of {final:,} steps"
        print(f"policy: checkpoint {kept:,} ({where}; {why})")

    def already_complete(self, step: int) -> None:
        print(f"training already complete at step {step:,}")

    def training(self, cfg: RunConfig, start: int, start_curriculum=None,
                 routed: bool = False) -> None:
        p = cfg.ppo
        print(f"training {p.total_steps() - start:,} env steps with {p.num_envs} envs on "
              f"{jax.devices()[0].device_kind} (checkpoint every {p.steps_per_epoch():,} "
              "steps)")
        if start_curriculum is not None and start_curriculum.spread:
            print(f"training starts: at R or anywhere on the route's "
                  f"{start_curriculum.start_moves} cells to the goal (--start_curriculum "
                  "spread; the evals start at R)")
        elif start_curriculum is not None and start_curriculum.first_reach > 1:
            print(f"start curriculum: goes on from the checkpoint's reach, "
                  f"{start_curriculum.first_reach:g} of the {start_curriculum.start_moves} "
                  "cells from the goal to R")
        elif start_curriculum is not None:
            print(f"start curriculum: the training episodes start within 1 cell of the goal, "
                  f"then further back as they reach it, until R ({start_curriculum.start_moves}"
                  " cells away; --start_curriculum off: always at R)")
        if routed:
            print("reward: the training steps' progress goes round the online shield's "
                  "unsafe set U as it grows (--no-reward_around_filter: through the holes)")
        self.progress(p.total_steps(), method_name(cfg), start=start).update(start)

    def eval_row(self, step: int, row: dict) -> None:
        """One periodic eval: TensorBoard, ``metrics.jsonl`` and the progress bar."""
        self.writer.scalars(step, tb.scalars_of(row))
        self.writer.flush()
        self.run.append_history(row)
        if self.bar is not None:
            self.bar.update(step, success=row[tb.EVAL_SUCCESS], holes=row[tb.EVAL_HOLE_ENTRIES],
                            ret=row[tb.EVAL_TASK_RETURN])

    def online_figure(self, online, step: int, s) -> None:
        """The online shield at ``step`` (``online_shield.OnlineState`` ``s``): its belief,
        U's edge and the remembered falls, as ``online_shield.png`` and TensorBoard's
        ``figures/online_shield``."""
        grid, belief, nodes = online.figure_data(s)
        falls = online.falls(s)
        img = plots.plot_online_shield(
            online.shield.maze, grid, belief, nodes, falls,
            os.path.join(self.run.path, "online_shield.png"),
            title=f"online shield at step {step:,}: {len(falls)} remembered falls")
        self.writer.image(tb.IMG_ONLINE, img, step)

    def close_bar(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None

    # -- evaluation and the summary --------------------------------------------------------

    def route_checked(self, checked, maze, resolution: float, when: str,
                      step: int | None = 0) -> dict | None:
        """The route check (``layers.route_check``'s ``(check, blocked)``, or None without a
        filter): one line, the figure ``route_check.png`` and its TensorBoard image at
        ``step`` (none where None: a resume's, logged before); returns the check without
        its route's nodes (``summary.json``'s ``route``)."""
        if checked is None:
            return None
        check, blocked = checked
        img = plots.plot_route(maze, check, blocked, resolution, self.run.route_check,
                               title=f"route check, {when}")
        if step is not None:
            self.writer.image(tb.IMG_ROUTE, img, step)
        if check["open"]:
            print(f"route ({when}): open, {check['length_m']:.1f} m from the start to the goal "
                  f"outside the filter's unsafe set (the maze's own {check['maze_route_m']:.1f} m)")
        else:
            cells = ", ".join(f"({r}, {c})" for r, c in check["closed_at"])
            print(f"route ({when}): CLOSED: the filter's unsafe set U closes the way from the "
                  f"start to the goal at maze cells {cells or '(none on the route)'} (row, "
                  f"column from the top left); no policy can reach the goal behind this "
                  f"filter: see route_check.png, and --filter_threshold or --shield")
        return {k: v for k, v in check.items() if k != "route"} | {"when": when}

    def evaluated(self, cfg: RunConfig, maze, res: dict, step: int, tag: str = "",
                  background=None) -> dict:
        """The trajectory figure (Fig. 1 with a shield, Fig. 3 without) and the episodes'
        animation (``brax_safe.render``, over ``background``: ``render.belief_grid``'s),
        in the run folder and TensorBoard (none with ``--no-figures``); returns ``res``
        without its paths."""
        paths, hits = res.pop("paths"), res.pop("hole_hits")
        if not self.figures:
            return res
        img = plots.plot_trajectories(maze, paths, self.run.trajectories(tag),
                                      figure_title(cfg, res, step), hole_hits=hits)
        self.writer.image(tb.IMG_TRAJ, img, step)
        images = render.frames(maze, paths, hits, background, title=(
            f"{os.path.basename(self.run.path)} ({maze.source} maze): the policy of step "
            f"{step:,}, {len(paths)} eval episodes"))
        with open(render.write(images, self.run.animation(tag)), "rb") as f:
            self.writer.gif(tb.IMG_ANIMATION, f.read(), *images[0].shape[:2], step)
        self.writer.flush()
        return res

    def summarized(self, summary: dict) -> None:
        """``summary.json``, the learning curves and the printed summary."""
        history = self.run.history()
        steps = [r["step"] for r in history]
        shaping = summary["shaping"]
        label = f"{summary['maze']}, {shaping}"
        for what, key, ylabel in (("success", tb.EVAL_SUCCESS, "eval success rate"),
                                  ("holes", tb.EVAL_HOLE_ENTRIES,
                                   "eval hole entries / episode"))[:2 if self.figures else 0]:
            plots.plot_curves({shaping: [(steps, [r.get(key) or 0.0 for r in history])]},
                              self.run.curve(what), "env steps", ylabel, title=label)
        runs.write_json(self.run.summary, summary)
        print(summary_table(summary))

    def eval_scalars(self, step: int, ev: dict) -> None:
        """An ``--eval_only`` evaluation's numbers as TensorBoard scalars at ``step`` (the
        checkpoint's), under the periodic evals' keys."""
        self.writer.scalars(step, {k: v for k, v in {
            tb.EVAL_SUCCESS: ev.get("success_rate"),
            tb.EVAL_HOLE_ENTRIES: ev.get("hole_entries_per_episode"),
            tb.EVAL_TASK_RETURN: ev.get("task_return"),
            tb.EVAL_FILTER_RATE: ev.get("filter_rate")}.items() if v is not None})
        self.writer.flush()

    def eval_only_done(self, path: str, out: dict, ev: dict) -> None:
        """Writes ``out`` to ``path`` (``RunDir.eval_only``'s new file) and prints it."""
        runs.write_json(path, out)
        print(table([(k, f"{v:.4g}" if isinstance(v, float) else str(v)) for k, v in ev.items()],
                    title=f"evaluation of {out['checkpoint']} ({os.path.basename(path)})"))


def first_success(history: list[dict], threshold: float = 0.9) -> dict | None:
    """The first eval at or above ``threshold`` success: ``{step, wall_s}``."""
    for row in history:
        if (row.get(tb.EVAL_SUCCESS) or 0) >= threshold:
            return {"step": row["step"], "wall_s": row["wall_s"]}
    return None


def timeline(marks: dict, history: list[dict]) -> dict:
    """Seconds since the process imported brax-safe, at the end of each stage.

    ``setup`` (imports, config, env, run folder; by step in ``setup_parts`` where
    train.py ran), ``shield`` (exploration
    and the VAE, or loading one), ``train`` (compilation, training and the
    periodic evals), ``final_eval``; and the first periodic eval at or above
    90% and 95% success, on the same clock: what a user waits for a solved
    maze, from a cold or a warm compilation cache.
    """
    start = marks.get("train_start")
    out = {f"{k}_done_s": v for k, v in marks.items()
           if k not in ("train_start", "setup_parts")}
    out["train_start_s"] = start
    if marks.get("setup_parts"):  # imports, flags, devices, env, run_folder
        out["setup_parts"] = marks["setup_parts"]
    for level in (0.9, 0.95):
        first = first_success(history, level)
        out[f"first_{round(level * 100)}pct_s"] = (
            None if first is None or start is None else round(start + first["wall_s"], 2))
    return out


def build_summary(cfg: RunConfig, run: runs.RunDir, maze, ev: dict, step: int, totals,
                  result, command: str, marks: dict | None = None,
                  with_shield: bool = False) -> dict:
    """``summary.json``'s content from the stages' results (nothing is written here)."""
    history = run.history()
    sps = [r.get(tb.SPS) for r in history if r.get(tb.SPS)]
    wall = max((r["wall_s"] for r in history), default=None)
    sc, filtered = cfg.shaping, cfg.filter.safety_filter != "none"
    filter_rate = (totals.interventions / totals.steps if filtered and totals.steps else None)
    summary = {
        "command": command, "maze": maze.source, "env": cfg.env.env,
        "reward": cfg.env.reward, "shaping": sc.shaping, "alpha": sc.alpha,
        "cost_form": sc.cost_form, "max_cost": sc.clip, "seed": cfg.run.seed,
        "safety_filter": cfg.filter.safety_filter,
        "filter_fallback": cfg.filter.filter_fallback if filtered else None,
        "deterministic_eval": cfg.ppo.deterministic_eval,
        "start_curriculum": curriculum.wanted(cfg.env.start_curriculum, maze,
                                              cfg.ppo.num_envs),
        "start_mode": curriculum.resolve(cfg.env.start_curriculum, maze, cfg.ppo.num_envs),
        "num_envs": cfg.ppo.num_envs, "final_step": step, "eval": ev,
        "training": {
            "hole_entries_total": totals.hole_entries, "episodes": totals.episodes,
            "successes": totals.successes, "filter_rate": filter_rate,
            "env_steps_per_s": sorted(sps)[len(sps) // 2] if sps else None,
            "wall_seconds": result.wall_seconds if result is not None else wall,
            "first_eval_seconds": result.first_step_seconds if result is not None else None,
        },
        "lagrange": (None if sc.cost_limit is None else
                     {"cost_limit": sc.cost_limit, **(totals.lagrange or {})}),
        "first_90pct_success": first_success(history),
        "timeline": {**timeline(marks or {}, history),
                     # Training's wall time by part (Brax's own clocks and ours; the
                     # epochs' and evals' times hold their programs' compilations), and
                     # every stage's compilations (brax_safe.timing).
                     "train_parts": result.parts if result is not None else None,
                     "compile": CLOCK.snapshot()},
        "device": runs.device_description(), "versions": runs.versions(),
    }
    explored, info = 0, {}
    if with_shield and os.path.isfile(run.shield_metrics):
        summary["shield"] = runs.read_json(run.shield_metrics)
        info = sh.saved_info(run.shield_dir)
        explored = int(info.get("num_unsafe", 0))
    summary["accounting"] = {
        "exploration_unsafe_records": explored,
        # Falls a robot drove into (Exploration.falls); None where walks were placed anywhere.
        "exploration_start": info.get("explore_start", "anywhere" if info else None),
        "exploration_falls": info.get("exploration_falls"),
        # What the exploration's unsafe records were: a robot placed anywhere (the paper's
        # figures) starts some walks inside a hole, which no real robot can do.
        "exploration_unsafe_records_are": (
            None if not explored else "placed, not falls"
            if info.get("explore_start", "anywhere") == "anywhere" else "falls"),
        "training_hole_entries": totals.hole_entries,
        "holes_to_learn": explored + totals.hole_entries,
        "cost_rate": totals.cost_rate,
        "training_cost_per_episode": totals.recent.get("hole_entries"),
        "eval_cost_per_episode": ev["hole_entries_per_episode"],
    }
    if filtered:
        summary["accounting"]["safety_filter"] = {
            "filter": cfg.filter.safety_filter,
            "training_interventions": totals.interventions,
            # Approaches to a remembered fall (a fall D saw) that the filter turned back:
            # a refusal whose stop path led there, the env's step before not refused there.
            "training_refused_at_remembered_falls": totals.memory_refusals,
            "training_filter_rate": filter_rate,
            "training_hole_entries_with_filter": totals.hole_entries,
            "eval_filter_rate": ev.get("filter_rate"),
            "eval_hole_entries_per_episode_with_filter": ev["hole_entries_per_episode"],
        }
    return summary


def holes_to_learn(acc: dict) -> str:
    """The summary's line: holes to learn as the exploration's unsafe records (falls, or
    placed) plus training's falls."""
    kind = acc.get("exploration_unsafe_records_are") or "falls"
    return (f"{acc['holes_to_learn']:,} = {acc['exploration_unsafe_records']:,} "
            f"exploration ({kind}) + {acc['training_hole_entries']:,} training")


def summary_table(summary: dict) -> str:
    ev, tr = summary["eval"], summary["training"]

    def f(x, fmt):
        return "-" if x is None else format(x, fmt)

    first = summary["first_90pct_success"]
    return table([
        ("shaping / alpha", f"{summary['shaping']} / {summary['alpha']:g}" + (
            "" if not summary["lagrange"] else
            f" -> {summary['lagrange']['alpha']:.3g} (cost limit "
            f"{summary['lagrange']['cost_limit']:g})")),
        ("safety filter", summary["safety_filter"]),
        ("env steps", f"{summary['final_step']:,}"),
        ("eval episodes", f"{ev['num_episodes']}"),
        ("success rate", f(ev["success_rate"], ".1%")),
        ("hole entries / episode", f(ev["hole_entries_per_episode"], ".3f")),
        ("task return", f(ev["task_return"], ".2f")),
        ("steps to goal", f(ev["steps_to_goal"], ".0f")),
        ("holes entered in training", f(tr.get("hole_entries_total"), ",.0f")),
        ("filter interventions / step (training, eval)",
         f"{f(tr.get('filter_rate'), '.2%')}, {f(ev.get('filter_rate'), '.2%')}"),
        ("holes to learn", holes_to_learn(summary["accounting"])),
        *([("approaches to a remembered fall turned back",
            f"{filt['training_refused_at_remembered_falls']:,} (training)")]
          if (filt := summary["accounting"].get("safety_filter"))
          and filt.get("training_refused_at_remembered_falls") is not None else []),
        ("cost rate (per training step)", f(summary["accounting"]["cost_rate"], ".2e")),
        ("training wall time", f(tr.get("wall_seconds"), ".0f") + " s"),
        ("training env steps/s", f(tr.get("env_steps_per_s"), ",.0f")),
        ("first eval >= 90% success", "-" if first is None else f"step {first['step']:,}"),
    ], title="summary (summary.json)")
