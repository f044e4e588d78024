#!/bin/bash
# The benchmark rows of the safety-filter check on one GPU, alone on the machine (its own call:
# compiling the two programs takes more than 170 s, so no time limit of its own).
# Run: bash results/safety/gpu/call11_benchmark.sh
set -u
python3 -m brax_safe.benchmark --what appo appo_filter --num_envs 2048 --jobs 2 \
    --json "${OUT:-.}/benchmark_gpu_filter.json"
