#!/bin/bash
# Time to a solved maze on one GPU, alone on a fresh machine: the default run cold (empty
# compilation cache), then the same command with another seed, warm (the cache the first one
# filled), each with JAX_LOG_COMPILES so the log says which programs compiled and when.
# Run: bash results/benchmarks_gpu/call_time_to_solve.sh   (writes under $OUT)
# Try on the CPU at a tiny size: TRAIN_FLAGS="<the tests' tiny flags>" OUT=/tmp/out bash ...
# (TRAIN_FLAGS comes after train.py's flags, so it wins; ONLY_COLD=1 skips the warm run.)
set -u
out=${OUT:-/tmp/out}; mkdir -p "$out"
{ nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader
  python3 -c "import sys,jax,brax,mujoco,flax,optax;print(sys.version.split()[0],'jax',jax.__version__,'brax',brax.__version__,'mujoco',mujoco.__version__,'flax',flax.__version__,'optax',optax.__version__)"
  git rev-parse HEAD 2>/dev/null; } > "$out/machine.txt" 2>&1
export JAX_COMPILATION_CACHE_DIR=/tmp/jax-cache-ttS PYTHONUNBUFFERED=1
# Does this jax hoist closed-over arrays (brax_safe/__init__: compile once, run many)?
python3 results/benchmarks_gpu/probe_constants.py > "$out/probe_constants.txt" 2>&1
for kind in cold warm; do
  s=$(date +%s.%N); seed=0; [ "$kind" = warm ] && seed=1
  JAX_LOG_COMPILES=1 timeout "${LIMIT:-230}" python3 train.py --num_envs 2048 --seed $seed \
      ${TRAIN_FLAGS:-} --run_dir runs/gpu/default_$kind > "$out/$kind.log" 2>&1
  rc=$?
  if [ "$kind" = cold ] && [ $rc -ne 0 ] && [ $rc -ne 124 ]; then
    # The hoisting switch failed on this jax: say so, and run without it.
    echo "cold rc=$rc with hoisted constants; again without" >> "$out/machine.txt"
    export JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS=False
    rm -rf runs/gpu/default_cold "$JAX_COMPILATION_CACHE_DIR"
    JAX_LOG_COMPILES=1 timeout "${LIMIT:-230}" python3 train.py --num_envs 2048 --seed $seed \
        ${TRAIN_FLAGS:-} --run_dir runs/gpu/default_$kind > "$out/$kind.log" 2>&1
    rc=$?
  fi
  echo "$kind rc=$rc process wall $(python3 -c "import time;print(round(time.time()-$s,1))") s" >> "$out/machine.txt"
  # After each run, so that a call cut short still brings back the runs it finished.
  find runs/gpu \( -name summary.json -o -name metrics.jsonl -o -name config.json \) -print0 \
    | tar -czf "$out/runs.tar.gz" --null -T -
  [ -n "${ONLY_COLD:-}" ] && break
done
cat "$out/machine.txt"
