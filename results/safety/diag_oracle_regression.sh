#!/bin/bash
# The two diagnostic reruns of results/safety/README.md ("The filter's final code and the oracle
# runs"): narrow seed 0 with the oracle filter, (a) with the improvement rule back at 1 cm,
# (b) with the filter's model at 4 substeps (the rest of the final code unchanged). Run from the
# project root; both side by side on the 2-core machine took about 9 minutes.
python3 -c "
import brax_safe.safety_filter as sf
sf.IMPROVE = 1e-2
from brax_safe import cli
cli.main(['--shaping', 'none', '--safety_filter', 'oracle', '--maze', 'narrow', '--seed', '0',
          '--run_dir', 'runs/diag/improve_1cm_narrow_s0'])" &
python3 -c "
import dataclasses
import brax_safe.safety_filter as sf
orig = sf.PointModel.from_mj_model.__func__
sf.PointModel.from_mj_model = classmethod(lambda cls, m: dataclasses.replace(orig(cls, m), substeps=4))
from brax_safe import cli
cli.main(['--shaping', 'none', '--safety_filter', 'oracle', '--maze', 'narrow', '--seed', '0',
          '--run_dir', 'runs/diag/substeps4_narrow_s0'])" &
wait
