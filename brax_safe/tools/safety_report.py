"""Tables and curves of results/safety/ from the committed runs (summary.json + metrics.jsonl).

    python -m brax_safe.tools.safety_report            # prints the tables, writes the figures

A run folder ``runs/<group>_s<seed>/`` belongs to the row ``<group>``. For
each row: the mean, the sample standard deviation and a 95% t interval over
seeds (scipy) of eval success, eval holes per episode, holes entered while
training, holes to learn and the filter's intervention rate; the figures
plot the cumulative training holes and the eval success against env steps,
mean over seeds with the seeds' range shaded.
"""

from __future__ import annotations

import glob
import json
import os
import re
from collections import defaultdict

import numpy as np

from brax_safe import tools

#: The page these tables and figures belong to, from the project root (run it from there).
HERE = os.path.join("results", "safety")


def load(pattern: str = "*", page: str = HERE):
    """``{row: [run, ...]}`` of ``page/runs/<row>_s<seed>/``."""
    groups = defaultdict(list)
    for d in sorted(glob.glob(os.path.join(page, "runs", pattern))):
        m = re.match(r"(.+)_s(\d+)$", os.path.basename(d))
        if not m:
            continue
        rows = [json.loads(line) for line in open(os.path.join(d, "metrics.jsonl"))
                if line.strip()]
        path = os.path.join(d, "summary.json")
        summary = json.load(open(path)) if os.path.exists(path) else None
        groups[m.group(1)].append({"seed": int(m.group(2)), "rows": rows, "summary": summary})
    return groups


def stats(xs):
    """``mean ± sd [lo, hi]`` over seeds (sample sd, 95% t interval)."""
    from scipy import stats as st

    xs = np.asarray([x for x in xs if x is not None], float)
    if len(xs) == 0:
        return "-"

    def f(x):
        return f"{x:,.0f}" if abs(x) >= 100 else f"{x:.3g}"

    if len(xs) == 1:
        return f"{f(xs[0])} (1 seed)"
    m, sd = xs.mean(), xs.std(ddof=1)
    sd = 0.0 if sd < 1e-9 * max(1.0, abs(m)) else sd
    h = st.t.ppf(0.975, len(xs) - 1) * sd / np.sqrt(len(xs))
    return f"{f(m)} ± {f(sd)} [{f(m - h)}, {f(m + h)}]"


def at_step(rows, step):
    """The last eval row at or before ``step``."""
    best = None
    for r in rows:
        if r["step"] <= step:
            best = r
    return best


def table(groups, names, step=None):
    """One markdown row per group: final runs (``summary.json``), or the evals at ``step``."""
    head = ("| row | seeds | env steps | eval success | eval holes / episode | holes while "
            "training | holes to learn | filter rate (training) | per seed: training holes |")
    out = [head, "|" + "---|" * 9]
    for name in names:
        runs = groups.get(name, [])
        if not runs:
            continue
        succ, holes, train, learn, rate, steps, per = [], [], [], [], [], [], []
        for r in runs:
            if step is None and r["summary"] is not None:
                s = r["summary"]
                succ.append(s["eval"]["success_rate"])
                holes.append(s["eval"]["hole_entries_per_episode"])
                train.append(s["accounting"]["training_hole_entries"])
                learn.append(s["accounting"]["holes_to_learn"])
                rate.append(s["training"].get("filter_rate"))
                steps.append(s["final_step"])
            else:
                row = at_step(r["rows"], step if step is not None else 1e18)
                succ.append(row.get("eval/success_rate"))
                holes.append(row.get("eval/episode_hole_entries"))
                train.append(row.get("training/total_hole_entries"))
                learn.append(None)
                rate.append(row.get("training/filter_rate"))
                steps.append(row["step"])
            per.append(f"{train[-1]:,.0f}" if train[-1] is not None else "-")
        step_txt = (f"{min(steps):,}" if min(steps) == max(steps)
                    else f"{min(steps):,}-{max(steps):,}")
        out.append(f"| {name} | {len(runs)} | {step_txt} | {stats(succ)} | {stats(holes)} | "
                   f"{stats(train)} | {stats(learn)} | {stats(rate)} | {' / '.join(per)} |")
    return "\n".join(out)


def last_third_cost(rows):
    """Training holes per episode over the last third of training: the mean of the epochs'
    ``training/episode_hole_entries`` at or after 2/3 of the final step (Eq. 2's C)."""
    end = rows[-1]["step"]
    xs = [r.get("training/episode_hole_entries") for r in rows if r["step"] >= end * 2 / 3]
    xs = [x for x in xs if x is not None]
    return float(np.mean(xs)) if xs else None


def lagrange_table(groups, names):
    """The CMDP table: fixed alpha against the PID Lagrangian, final runs."""
    head = ("| row | seeds | eval success | eval holes / episode | holes while training | "
            "training holes / episode, last third | cost rate (holes / step) | final alpha | "
            "per seed: last-third cost |")
    out = [head, "|" + "---|" * 9]
    for name in names:
        runs = [r for r in groups.get(name, []) if r["summary"] is not None]
        if not runs:
            continue
        succ, holes, train, third, rate, alpha = [], [], [], [], [], []
        for r in runs:
            s = r["summary"]
            succ.append(s["eval"]["success_rate"])
            holes.append(s["eval"]["hole_entries_per_episode"])
            train.append(s["accounting"]["training_hole_entries"])
            third.append(last_third_cost(r["rows"]))
            rate.append(s["accounting"]["cost_rate"])
            alpha.append(None if s["shaping"] == "none"
                         else (s.get("lagrange") or {}).get("alpha", s["alpha"]))
        per = " / ".join(f"{x:.3f}" for x in third)
        out.append(f"| {name} | {len(runs)} | {stats(succ)} | {stats(holes)} | {stats(train)} | "
                   f"{stats(third)} | {stats(rate)} | {stats(alpha)} | {per} |")
    return "\n".join(out)


def curves(groups, names, key, ylabel, path, title, max_step=None):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4))
    for name in names:
        runs = groups.get(name, [])
        if not runs:
            continue
        grid = sorted({r["step"] for run in runs for r in run["rows"]})
        if max_step is not None:
            grid = [s for s in grid if s <= max_step]
        ys = []
        for run in runs:
            xs = [r["step"] for r in run["rows"]]
            vs = [r.get(key) or 0.0 for r in run["rows"]]
            ys.append(np.interp(grid, xs, vs, right=np.nan))
        ys = np.asarray(ys)
        mean = np.nanmean(ys, 0)
        ax.plot(grid, mean, label=f"{name} ({len(runs)} seeds)")
        ax.fill_between(grid, np.nanmin(ys, 0), np.nanmax(ys, 0), alpha=0.2)
    ax.set_xlabel("env steps")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def few_falls_table(groups, names):
    """Holes to learn, exploration's share apart, and each row's factor under plain PPO's
    training holes (the few-falls issue's bar: 10 times fewer, 30 the aim)."""
    ppo = [r["summary"]["accounting"]["training_hole_entries"]
           for r in groups.get(names[0], []) if r["summary"]]
    ppo_mean = float(np.mean(ppo)) if ppo else None
    head = ("| row | seeds | eval success | eval holes / episode | exploration's unsafe "
            "records | holes while training | holes to learn | times fewer than plain PPO | "
            "per seed: holes to learn |")
    out = [head, "|" + "---|" * 9]
    for name in names:
        runs = [r for r in groups.get(name, []) if r["summary"] is not None]
        if not runs:
            continue
        acc = [r["summary"]["accounting"] for r in runs]
        learn = [a["holes_to_learn"] for a in acc]
        factor = (f"{ppo_mean / max(np.mean(learn), 1e-9):.1f}" if ppo_mean and
                  name != names[0] else "-")
        ev = [r["summary"]["eval"] for r in runs]
        out.append(
            f"| {name} | {len(runs)} | {stats([e['success_rate'] for e in ev])}"
            f" | {stats([e['hole_entries_per_episode'] for e in ev])} | "
            f"{stats([a['exploration_unsafe_records'] for a in acc])} | "
            f"{stats([a['training_hole_entries'] for a in acc])} | {stats(learn)} | {factor} | "
            f"{' / '.join(f'{x:,}' for x in learn)} |")
    return "\n".join(out)


def holes_to_learn_curves(groups, names, path, title):
    """Cumulative holes to learn against env steps: the exploration's unsafe records at step
    0, then each eval's training holes on top; mean over seeds, range shaded, log scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4))
    for name in names:
        runs = [r for r in groups.get(name, []) if r["summary"] is not None]
        if not runs:
            continue
        grid = sorted({r["step"] for run in runs for r in run["rows"]})
        ys = []
        for run in runs:
            explored = run["summary"]["accounting"]["exploration_unsafe_records"]
            xs = [r["step"] for r in run["rows"]]
            vs = [explored + (r.get("training/total_hole_entries") or 0.0) for r in run["rows"]]
            ys.append(np.interp(grid, xs, vs, right=np.nan))
        ys = np.maximum(np.asarray(ys), 1.0)
        ax.plot(grid, np.nanmean(ys, 0), label=f"{name} ({len(runs)} seeds)")
        ax.fill_between(grid, np.nanmin(ys, 0), np.nanmax(ys, 0), alpha=0.2)
    ax.set_yscale("log")
    ax.set_xlabel("env steps (training; exploration's records at 0)")
    ax.set_ylabel("holes to learn, cumulative")
    ax.set_title(title)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


#: The few-falls rows (CPU mode, default maze, today's defaults), plain PPO first.
FEW_FALLS = ["cpu_ppo_akl_default",
             "cpu_appo_akl_default", "cpu_appo_vae_filter_akl_default",
             "cpu_appo_place4k_akl_default", "cpu_appo_place4k_vae_filter_akl_default",
             "cpu_appo_floor_akl_default", "cpu_appo_floor_vae_filter_akl_default",
             "cpu_appo_online_floor_akl_default", "cpu_appo_online_floor_vae_filter_akl_default",
             "cpu_appo_online_empty_vae_filter_akl_default",
             "cpu_appo_online_idle10_floor_vae_filter_akl_default"]
#: The same at twice the steps (--num_timesteps 5120000).
FEW_FALLS_5M = ["cpu_ppo_5m_akl_default", "cpu_appo_online_5m_floor_vae_filter_akl_default",
                "cpu_appo_online_5m_empty_vae_filter_akl_default"]


def main(argv: list[str] | None = None) -> int:
    """Prints the tables; writes the figures unless ``--no-figures``."""

    p = tools.Parser("safety_report", description=__doc__.splitlines()[0])
    p.add_argument("--no-figures", dest="figures", action="store_false",
                   help="print the tables only")
    figures = p.parse_args(argv).figures
    groups = load()
    if not figures:
        curves = holes_to_learn_curves = lambda *a, **k: None  # noqa: E731
    cpu = ["cpu_ppo_default", "cpu_appo_default", "cpu_appo_vae_filter_default",
           "cpu_appo_vae_filter_penalty_default", "cpu_appo_vae_filter_penalty_t03_default",
           "cpu_ppo_oracle_filter_default",
           "cpu_ppo_oracle_filter_field", "cpu_ppo_oracle_filter_narrow",
           "cpu_appo_vae_filter_steer_default", "cpu_ppo_oracle_filter_steer_default",
           "cpu_appo_vae_filter_seen_default"]
    # Brax's KL-adaptive learning rate (--learning_rate_schedule adaptive_kl, 2026-12-17).
    akl = ["cpu_ppo_akl_default", "cpu_appo_akl_default", "cpu_appo_vae_filter_akl_default"]
    gpu = ["gpu_ppo_default", "gpu_appo_vae_filter_default"]
    print("## CPU mode\n")
    print(table(groups, cpu))
    print("\n## CPU mode, KL-adaptive learning rate (today's defaults)\n")
    print(table(groups, akl))
    print("\n## GPU, final\n")
    print(table(groups, gpu))
    common = min(max(r["step"] for r in run["rows"]) for g in gpu for run in groups.get(g, []))
    print(f"\n## GPU, at the same step ({common:,})\n")
    print(table(groups, gpu, step=common))
    lag_cpu = ["cpu_ppo_default", "cpu_appo_default", "cpu_ppolag_default",
               "cpu_appolag_default"]
    print("\n## The CMDP's threshold d = 0.1 (CPU mode)\n")
    print(lagrange_table(groups, lag_cpu))
    lag_akl = ["cpu_ppo_akl_default", "cpu_appo_akl_default", "cpu_ppolag_akl_default",
               "cpu_appolag_akl_default", "cpu_appolag_vae_filter_akl_default"]
    print("\n## The CMDP's threshold d = 0.1 (CPU mode, KL-adaptive learning rate)\n")
    print(lagrange_table(groups, lag_akl))
    print("\n## The CMDP's threshold d = 0.1 (GPU, 2048 envs, 10M steps)\n")
    print(lagrange_table(groups, ["gpu_ppo_default", "gpu_ppolag_default"]))
    curves(groups, lag_cpu[2:] + lag_akl[2:], "charts/alpha", "alpha (the Lagrange multiplier)",
           os.path.join(HERE, "curve_cpu_alpha.png"), "CPU: alpha under --cost_limit 0.1")
    curves(groups, lag_cpu + lag_akl[2:], "training/episode_hole_entries",
           "training holes per episode", os.path.join(HERE, "curve_cpu_cost.png"),
           "CPU: training cost per episode (d = 0.1)")
    print("\n## Holes to learn (CPU mode, today's defaults)\n")
    print(few_falls_table(groups, FEW_FALLS))
    print("\n## Holes to learn at twice the steps (CPU mode)\n")
    print(few_falls_table(groups, FEW_FALLS_5M))
    holes_to_learn_curves(groups, FEW_FALLS + FEW_FALLS_5M,
                          os.path.join(HERE, "curve_cpu_holes_to_learn.png"),
                          "CPU: holes to learn, exploration included (default maze)")
    v2 = ["cpu_ppo_default", "cpu_appo_default", "cpu_appo_vae_filter_seen_default", *akl]
    for names, tag, stop in ((v2, "cpu", None), (gpu, "gpu", common)):
        curves(groups, names, "training/total_hole_entries", "holes entered while training",
               os.path.join(HERE, f"curve_{tag}_training_holes.png"),
               f"{tag.upper()}: cumulative training holes (default maze)", stop)
        curves(groups, names, "eval/success_rate", "eval success rate",
               os.path.join(HERE, f"curve_{tag}_success.png"),
               f"{tag.upper()}: eval success (default maze)", stop)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
