"""Does this jax hoist closed-over arrays out of the compiled program, so that two runs whose
programs differ only in such an array (a seed's VAE weights) share one persistent-cache entry?

Runs itself twice per setting in fresh processes (two seeds, one cache folder) and prints,
for each, the cache hits and misses of a pmapped program (Brax's PPO pmaps its epoch) that
closes over a 256 x 256 array. Settings: jax's default, and JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS
=True (jax's transitional flag; on jax 0.10.2 it hoists under jit but breaks pmap).
Run: python3 -m brax_safe.tools.probe_constants
"""

import os
import subprocess
import sys
import tempfile


def child(seed: int) -> None:
    import jax
    import jax.numpy as jnp
    import numpy as np
    from jax import monitoring

    events = []
    monitoring.register_event_listener(lambda e, **k: events.append(e))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    w = jnp.asarray(np.random.RandomState(seed).randn(256, 256).astype(np.float32))
    expect = float(np.tanh(np.ones((1, 256), np.float32) @ np.asarray(w)).sum())

    @jax.pmap
    def f(x):
        return jnp.tanh(x @ w).sum()

    try:
        got = float(f(jnp.ones((1, 1, 256)))[0])
        ok = abs(got - expect) < 1e-2 * max(1.0, abs(expect))
    except Exception as e:  # noqa: BLE001  (the probe reports whatever breaks)
        print(f"seed {seed}: error {type(e).__name__}: {str(e)[:120]}")
        return
    hits = sum(e.endswith("cache_hits") for e in events)
    misses = sum(e.endswith("cache_misses") for e in events)
    print(f"seed {seed}: result {'right' if ok else 'WRONG'}, cache hits {hits}, "
          f"misses {misses}  (jax {jax.__version__})")


def main() -> None:
    for flag in (None, "True"):
        with tempfile.TemporaryDirectory() as cache:
            env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=cache)
            if flag:
                env["JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS"] = flag
            print(f"JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS={flag or '(unset)'}:")
            for seed in (0, 1):
                out = subprocess.run(
                    [sys.executable, "-m", "brax_safe.tools.probe_constants", str(seed)],
                    env=env, capture_output=True, text=True)
                print("  " + (out.stdout.strip() or out.stderr.strip()[-300:]))


if __name__ == "__main__":
    child(int(sys.argv[1])) if len(sys.argv) > 1 else main()
