#!/bin/bash
# The GPU check of the safety filter in one call (about 8 minutes): the benchmark's appo and
# appo_filter rows at 2048 envs, timed alone first; then APPO + VAE filter at 2048 envs, 3 seeds
# side by side, to 10M steps or the job limit. Run: bash results/safety/gpu/call6_gpu.sh
set -u
timeout 170 python3 -m brax_safe.benchmark --what appo appo_filter --num_envs 2048 --jobs 2 \
    --json "${OUT:-.}/benchmark_gpu_filter.json"
: > .gpu/jobs6.txt
for s in 0 1 2; do
  echo "python3 train.py --num_envs 2048 --num_timesteps 10000000 --safety_filter vae --seed $s --run_dir runs/batch/gpu_appo_vae_filter_default_s$s" >> .gpu/jobs6.txt
done
bash .gpu/gpu-batch.sh .gpu/jobs6.txt 3 ${JOB_LIMIT:-290}
