# The benchmark rows of the safety-filter check on one GPU (its own call: about 4-5 minutes).
python3 -m brax_safe.benchmark --what ppo appo appo_filter --num_envs 2048 8192 --jobs 3 \
    --json "${OUT:-.}/benchmarks_gpu_filter.json"
