"""How much of each hole the shield's unsafe set U = {b > threshold} covers.

    python -m brax_safe.tools.shield_coverage RUN_DIR [RUN_DIR ...] [--threshold 0.5]

For each run's shield (``RUN_DIR/shield``) and each hole of its maze: the
fraction of the hole disc's area (sampled on a 1 cm grid) where the
posterior-mean belief, Eqs. (4) and (8), exceeds the threshold, the least
belief in the disc, and the fraction the VAE filter would let a robot's
centre reach: where the clearance field (the distance to U, less a grid
diagonal) exceeds the filter's clearance (``--filter_margin`` plus the
grid's lookup error). A hole with such points is one the VAE filter cannot
keep a robot out of, and one that ``--shaping vae`` prices too low.
"""

from __future__ import annotations

import json
import os

import jax.numpy as jnp
import numpy as np

import brax_safe  # noqa: F401
from brax_safe import safety_filter as sf
from brax_safe import shield as sh
from brax_safe import tools


def coverage(run_dir: str, threshold: float = 0.5, margin: float = 0.05) -> dict:
    shield = sh.load_shield(os.path.join(run_dir, "shield"))
    maze = shield.maze
    fn = sh.belief_fn(shield, num_samples=1)
    field = sf.ClearanceField.from_shield(shield, threshold)
    clearance = margin + field.lookup_error
    r = maze.hole_radius
    g = np.arange(-r, r + 1e-9, 0.01)
    dx, dy = np.meshgrid(g, g)
    inside = dx ** 2 + dy ** 2 <= r ** 2
    holes = []
    for cx, cy in np.asarray(maze.hole_centers):
        xy = np.stack([cx + dx[inside], cy + dy[inside]], -1).astype(np.float32)
        b = np.asarray(fn(shield.params, jnp.asarray(xy), None))
        d = np.asarray(field(jnp.asarray(xy)))
        holes.append({"centre": [round(float(cx), 3), round(float(cy), 3)],
                      "covered": round(float((b > threshold).mean()), 3),
                      "least_belief": round(float(b.min()), 3),
                      "reachable": round(float((d > clearance).mean()), 3)})
    return {"run": run_dir, "threshold": threshold, "margin": margin, "holes": holes,
            "fully_covered": sum(h["covered"] == 1.0 for h in holes),
            "least_covered": min(h["covered"] for h in holes),
            "reachable_holes": sum(h["reachable"] > 0 for h in holes)}


def main():
    p = tools.Parser("shield_coverage", description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+")
    p.add_argument("--threshold", type=float, default=0.5)
    p.add_argument("--margin", type=float, default=0.05, help="the filter's --filter_margin")
    p.add_argument("--json")
    a = p.parse_args()
    out = [coverage(r, a.threshold, a.margin) for r in a.runs]
    for o in out:
        print(f"{o['run']}: {o['fully_covered']}/{len(o['holes'])} holes fully in U; "
              f"least covered {o['least_covered']:.1%}; {o['reachable_holes']} with points "
              "the VAE filter lets a robot's centre reach")
        for h in o["holes"]:
            print(f"  hole at {h['centre']}: {h['covered']:.1%} in U, least belief "
                  f"{h['least_belief']:.2f}, {h['reachable']:.1%} reachable")
    if a.json:
        import sys

        with open(a.json, "w") as f:
            json.dump({"command": "python " + " ".join(sys.argv), "shields": out}, f, indent=1)


if __name__ == "__main__":
    main()
