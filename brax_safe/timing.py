"""Where a run's time goes: jax's compilations by stage and program, and the host's own work.

jax reports every compilation through ``jax.monitoring``: the MLIR lowering
(``/jax/core/compile/jaxpr_to_mlir_module_duration``) and XLA's compile, or
its load from the persistent cache (``/jax/core/compile/backend_compile_duration``),
each with the program's name, and each persistent-cache hit and miss.
:data:`CLOCK` listens to them from ``runtime.setup`` on and files
each under the stage the pipeline is in (``setup``, ``shield``, ``train``,
``final_eval``) and, in training, under the program: Brax's training epoch,
its periodic eval, or other (resets, initialisation). Tracing
(``jaxpr_trace_duration``) is kept apart: nested functions report it inside
their callers' time, so it cannot be summed.

The host's own work in training (writing checkpoints; logging: TensorBoard,
``metrics.jsonl`` and the online shield's diagnostics) is timed by
``brax_safe.appo.CheckpointGuard`` through :meth:`Clock.host`.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections import defaultdict

from jax import monitoring

TRACE = "/jax/core/compile/jaxpr_trace_duration"
LOWER = "/jax/core/compile/jaxpr_to_mlir_module_duration"
BACKEND = "/jax/core/compile/backend_compile_duration"
CACHE_HIT = "/jax/compilation_cache/cache_hits"
CACHE_MISS = "/jax/compilation_cache/cache_misses"


def program_kind(name: str) -> str:
    """Which of Brax's programs a compiled module is: ``epoch`` (Brax's pmapped training
    epoch, which jax >= 0.10 compiles as ``jit(_fun)``, as it does Brax's pmapped reset),
    ``eval`` or ``other``."""
    if "training_epoch" in name or name == "jit(_fun)":
        return "epoch"
    if "eval_unroll" in name:
        return "eval"
    return "other"


class Clock:
    """Compile seconds, programs compiled and cache hits, by stage (and, in training, by
    program kind); host seconds by what they were spent on. Thread-safe."""

    def __init__(self):
        self._lock = threading.Lock()
        self.stage = "setup"
        self.compile_s: dict[str, float] = defaultdict(float)
        self.trace_s: dict[str, float] = defaultdict(float)
        self.programs: dict[str, int] = defaultdict(int)
        self.by_kind: dict[str, float] = defaultdict(float)  # training's compile, by program
        self.by_name: dict[str, float] = defaultdict(float)  # training's compile, by name
        self.cache_hits: dict[str, int] = defaultdict(int)
        self.cache_misses: dict[str, int] = defaultdict(int)
        self.host_s: dict[str, float] = defaultdict(float)
        self._listening = False

    def on_duration(self, event: str, duration: float, **kw) -> None:
        with self._lock:
            if event == TRACE:
                self.trace_s[self.stage] += duration
            elif event in (LOWER, BACKEND):
                self.compile_s[self.stage] += duration
                if event == BACKEND:
                    self.programs[self.stage] += 1
                if self.stage == "train":
                    name = str(kw.get("fun_name", ""))
                    self.by_kind[program_kind(name)] += duration
                    self.by_name[name] += duration

    def on_event(self, event: str, **kw) -> None:
        with self._lock:
            if event == CACHE_HIT:
                self.cache_hits[self.stage] += 1
            elif event == CACHE_MISS:
                self.cache_misses[self.stage] += 1

    @contextlib.contextmanager
    def host(self, what: str):
        """Times a block of the host's own work (``checkpoint``, ``logging``)."""
        t0 = time.time()
        try:
            yield
        finally:
            with self._lock:
                self.host_s[what] += time.time() - t0

    def snapshot(self) -> dict:
        """Everything so far, rounded, as ``summary.json``'s ``timeline.compile``."""
        with self._lock:
            stages = sorted(set(self.compile_s) | set(self.trace_s) | set(self.cache_hits)
                            | set(self.cache_misses))
            return {
                "by_stage": {s: {"compile_s": round(self.compile_s.get(s, 0.0), 2),
                                 "trace_s": round(self.trace_s.get(s, 0.0), 2),
                                 "programs": self.programs.get(s, 0),
                                 "cache_hits": self.cache_hits.get(s, 0),
                                 "cache_misses": self.cache_misses.get(s, 0)}
                             for s in stages},
                "train_by_program": {k: round(v, 2) for k, v in sorted(self.by_kind.items())},
                "train_largest": {k: round(v, 2) for k, v in sorted(
                    self.by_name.items(), key=lambda kv: -kv[1])[:6]},
                "host_s": {k: round(v, 2) for k, v in sorted(self.host_s.items())},
            }


    def listen(self) -> None:
        """Starts listening to jax's compilation events (``runtime.setup``; once)."""
        if not self._listening:
            monitoring.register_event_duration_secs_listener(self.on_duration)
            monitoring.register_event_listener(self.on_event)
            self._listening = True


CLOCK = Clock()
