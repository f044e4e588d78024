#!/bin/bash
# One GPU call's share of a run longer than a call may be: trains RUN for at most SECONDS
# (train.py's own flags after them; a RUN with a config.json is continued with --resume, the
# README's "continue a killed run"), then stops it with Ctrl-C (SIGINT) and writes what the
# next call's --resume needs to $OUT/run.tar.gz: config.json, metrics.jsonl, the events file,
# the newest complete checkpoint with its online shield, the figures and summary.json (where
# the run ended), and the compilation cache to $OUT/cache.tar.gz. Unpack both in the project
# root and carry RUN's folder and .jax-cache to the next call:
#   bash results/mazes/gpu/segment.sh 300 runs/batch/gpu_maze_big_chain_s0 --num_envs 2048 --maze big --seed 0
# Resume restores the parameters, the normaliser, the reach, D and the VAE; Adam's moments
# and the env states start afresh at each segment (docs/method.md "Resume: what it keeps").
set -u
secs=$1; run=$2; shift 2
out=${OUT:-/tmp/out}; mkdir -p "$out"
export JAX_COMPILATION_CACHE_DIR=$PWD/.jax-cache PYTHONUNBUFFERED=1
if [ -f "$run/config.json" ]; then
  cmd=(python3 train.py --resume --run_dir "$run")
else
  cmd=(python3 train.py --run_dir "$run" "$@")
fi
python3 -c "from brax_safe.tools.jobs import describe_machine as d; d('$out/machine.txt')"
echo "${cmd[*]}" > "$out/segment.log"
t0=$(date +%s)
timeout -s INT -k 60 "$secs" "${cmd[@]}" >> "$out/segment.log" 2>&1
echo "rc=$? after $(( $(date +%s) - t0 )) s" >> "$out/segment.log"
newest=$(ls -d "$run"/checkpoints/[0-9]* 2>/dev/null | sort | tail -1)
keep=("$run"/config.json "$run"/metrics*.jsonl "$run"/events.out.tfevents.* "$run"/*.json
      "$run"/*.png "$run"/shield "$run"/shield_online)
[ -n "$newest" ] && keep+=("$newest")
[ -n "$newest" ] && [ -f "$run/online_shield/$((10#$(basename "$newest"))).npz" ] &&
  keep+=("$run/online_shield/$((10#$(basename "$newest"))).npz")
tar czf "$out/run.tar.gz" $(ls -d "${keep[@]}" 2>/dev/null | sort -u)
[ -d .jax-cache ] && tar czf "$out/cache.tar.gz" .jax-cache
ls -la "$out" >> "$out/segment.log"
