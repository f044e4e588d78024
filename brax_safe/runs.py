"""Run folders: one folder holds everything a run made. Host-side.

    runs/<name>/
      config.json        the RunConfig (brax_safe.config), the command, versions, device
      exploration.npz    the dataset D (Eq. 3), with its maze and seed
      shield/            the VAE shield (Orbax params + config.json)
      shield_metrics.json, shield_heatmap.png
      checkpoints/       Orbax policy checkpoints, one folder per env step
      metrics.jsonl      one row per eval
      events.out.tfevents.*   TensorBoard
      summary.json, trajectories.png, curve_success.png, curve_holes.png
      eval-<step>.json, trajectories_eval-<step>.png   (--eval_only)
      .lock              held by the one process that writes the folder

:class:`RunDir` owns this layout: every other module asks it for a path, the
eval history or the checkpoints, and none spells a file name. A folder is
created only after every input has been checked, and an existing one is
never written to unless the run is resumed.

What a user can rely on, as SQLite and Orbax offer it for their files:

- **One writer.** A process takes the folder's lock (``fcntl.flock`` on ``.lock``)
  before it writes anything and holds it to its end; a second one is refused with the
  holder's PID. The kernel releases the lock when its process dies, ``kill -9`` too.
- **Resume from the newest good checkpoint.** A checkpoint counts once its marker
  (``brax_safe.json``) is written, last; one that does not read back is named in one
  line, set aside as ``<step>.unreadable``, and the one before it is tried, down to the
  oldest. The eval history after the step restored moves to ``metrics.superseded.jsonl``.
- **Nothing deleted.** With no readable checkpoint, or a damaged ``config.json``, the
  run stops with one line and leaves every file as it was.
"""

from __future__ import annotations

import contextlib
import datetime
import fcntl
import json
import os
import platform
import sys


class RunError(ValueError):
    """A run folder that cannot be used as asked."""


class RunWriteError(RuntimeError):
    """A write into the run folder failed (a full disk, say): the run stops with one line;
    every checkpoint completed before stays."""


#: The locks this process holds: open files, kept open (and so locked) until it exits.
_LOCKS: dict[str, int] = {}


def versions() -> dict:
    """Versions of what shapes the numbers: Python, jax, brax, mujoco, ..."""
    out = {"python": platform.python_version()}
    for name in ("jax", "jaxlib", "brax", "mujoco", "flax", "optax", "orbax.checkpoint"):
        try:
            mod = __import__(name, fromlist=["__version__"])
            out[name] = getattr(mod, "__version__", "?")
        except ImportError:
            out[name] = None
    try:
        from importlib.metadata import version

        out["mujoco-mjx"] = version("mujoco-mjx")
    except Exception:
        out["mujoco-mjx"] = None
    return out


def device_description() -> dict:
    import jax

    d = jax.devices()[0]
    return {"platform": d.platform, "device_kind": d.device_kind,
            "device_count": jax.device_count(), "host": platform.node()}


def default_name(maze: str, stage: str, shaping: str, seed: int) -> str:
    stem = os.path.splitext(os.path.basename(maze))[0].replace(":", "-")  # gen:7 -> gen-7
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    tag = "shield" if stage == "shield" else shaping
    return f"{stem}-{tag}-seed{seed}-{stamp}"


def prepare(run_dir: str, resume: bool) -> str:
    """Checks that ``run_dir`` may be used, without creating it.

    Raises:
      RunError: it exists and ``resume`` is off, or ``resume`` is on and it
        holds no run to resume.
    """
    run_dir = os.path.abspath(run_dir)
    exists = os.path.exists(run_dir)
    if exists and not os.path.isdir(run_dir):
        raise RunError(f"--run_dir {run_dir} is a file, not a run folder: choose another "
                       "--run_dir")
    if resume:
        if not os.path.isfile(os.path.join(run_dir, "config.json")):
            raise RunError(f"--resume: no run to resume at {run_dir} (no config.json)")
    elif exists and (not os.path.isdir(run_dir) or os.listdir(run_dir)):
        raise RunError(
            f"run folder {run_dir} already exists; pass --resume to continue it, or choose "
            "another --run_dir"
        )
    return run_dir


#: Marks a checkpoint complete; written into it atomically and last.
CHECKPOINT_META = "brax_safe.json"


def kept_step(rows: list[dict], steps: list[int], cost_limit: float | None = None,
              ) -> tuple[int, str] | None:
    """The checkpoint a run hands over (``--policy_checkpoint best``): ``(step, why)``, or
    None where no checkpoint has an eval row.

    Its periodic evals rank the checkpoints (``rows``, ``metrics.jsonl``'s; ``steps``, the
    complete ones). With ``--cost_limit d`` the CMDP of Eq. (2) decides: of the
    checkpoints whose eval cost per episode is at most d, the one of the highest success
    rate; where none is, the one of the lowest cost. Without d, the highest success rate
    less the eval's hole entries per episode (an episode that falls counts as one lost).
    Ties go to the later checkpoint. A periodic eval is a few episodes (32 in CPU mode):
    the number to quote is a new evaluation of the kept checkpoint (the final eval and
    ``--eval_only`` use other seeds than the periodic evals), not its best periodic eval.
    """
    from brax_safe import tensorboard as tb  # its keys; tensorboardX only when asked

    have = set(steps)
    evals = [r for r in rows if r.get("step") in have and tb.EVAL_SUCCESS in r]
    if not evals:
        return None
    success = lambda r: float(r[tb.EVAL_SUCCESS])  # noqa: E731
    cost = lambda r: float(r.get(tb.EVAL_COST, r.get(tb.EVAL_HOLE_ENTRIES, 0.0)))  # noqa: E731
    if cost_limit is not None:
        feasible = [r for r in evals if cost(r) <= cost_limit]
        if feasible:
            best = max(feasible, key=lambda r: (success(r), r["step"]))
            return best["step"], (f"the highest eval success ({success(best):.3f}) of those "
                                  f"with eval cost at most d = {cost_limit:g}")
        best = max(evals, key=lambda r: (-cost(r), success(r), r["step"]))
        return best["step"], (f"none has eval cost at most d = {cost_limit:g}: the lowest "
                              f"({cost(best):.3f})")
    best = max(evals, key=lambda r: (success(r) - cost(r), r["step"]))
    return best["step"], (f"the highest eval success less holes per episode "
                          f"({success(best):.3f} - {cost(best):.3f})")


class RunDir:
    """One run's folder and its layout.

    Args:
      path: the folder (made absolute; Orbax refuses relative paths).
    """

    def __init__(self, path: str):
        self.path = os.path.abspath(path)

    def __repr__(self) -> str:
        return f"RunDir({self.path!r})"

    def file(self, name: str) -> str:
        return os.path.join(self.path, name)

    config = property(lambda self: self.file("config.json"))
    summary = property(lambda self: self.file("summary.json"))
    history_file = property(lambda self: self.file("metrics.jsonl"))
    exploration = property(lambda self: self.file("exploration.npz"))
    shield_dir = property(lambda self: self.file("shield"))
    shield_metrics = property(lambda self: self.file("shield_metrics.json"))
    shield_heatmap = property(lambda self: self.file("shield_heatmap.png"))
    checkpoints_dir = property(lambda self: self.file("checkpoints"))
    #: ``--shield online``: D and the VAE at each checkpoint, and the final shield.
    online_dir = property(lambda self: self.file("online_shield"))
    online_shield_dir = property(lambda self: self.file("shield_online"))

    def online_state(self, step: int) -> str:
        return os.path.join(self.online_dir, f"{step}.npz")

    def trajectories(self, tag: str = "") -> str:
        return self.file(f"trajectories{tag}.png")

    @property
    def route_check(self) -> str:
        return self.file("route_check.png")

    def animation(self, tag: str = "") -> str:
        """The final eval's episodes as a GIF (``brax_safe.render``)."""
        return self.file(f"animation{tag}.gif")

    def curve(self, what: str) -> str:
        return self.file(f"curve_{what}.png")

    def eval_only(self, step: int) -> str:
        """``eval-<step>.json``, or where an earlier ``--eval_only`` of that checkpoint wrote
        it (perhaps with other settings), the first free ``eval-<step>.<n>.json``: an
        evaluation never overwrites another."""
        path, n = self.file(f"eval-{step}.json"), 1
        while os.path.exists(path):
            n += 1
            path = self.file(f"eval-{step}.{n}.json")
        return path

    def has_config(self) -> bool:
        return os.path.isfile(self.config)

    def lock(self) -> None:
        """Makes this process the folder's one writer until :meth:`unlock` (it creates the
        folder). A lock left by a killed process is free again: the kernel releases it.

        Raises:
          RunError: another process holds it (the message names its PID).
        """
        if self.path in _LOCKS:
            return
        os.makedirs(self.path, exist_ok=True)
        fd = os.open(self.file(".lock"), os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 64).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise RunError(f"{self.path} is in use by another process (PID {holder}); wait "
                           "for it to end, or stop it") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        _LOCKS[self.path] = fd

    @contextlib.contextmanager
    def locked(self):
        """:meth:`lock` for a ``with`` block, then :meth:`unlock`."""
        self.lock()
        try:
            yield self
        finally:
            self.unlock()

    def run_config(self):
        """The run's ``RunConfig`` (``config.json``'s); RunError when there is none."""
        from brax_safe.config import RunConfig

        return RunConfig.from_json(self.read_config()["config"])

    def unlock(self) -> None:
        """Ends :meth:`lock` (the run is over)."""
        fd = _LOCKS.pop(self.path, None)
        if fd is not None:
            os.close(fd)  # closing the file releases its flock

    def write_config(self, cfg, command: str, maze) -> None:
        """``config.json`` of a new run: the resolved ``RunConfig``, the command, the
        machine and the maze."""
        os.makedirs(self.path, exist_ok=True)
        write_json(self.config, {
            "format": "brax-safe-run/2", "config": cfg.to_json(), "command": command,
            "ppo_total_steps": cfg.ppo.total_steps(), "versions": versions(),
            "device": device_description(), "maze_text": maze.to_text(),
            "maze_fingerprint": maze.fingerprint})

    def read_config(self) -> dict:
        """``config.json``'s content (RunError when there is none, or of an older format)."""
        if not self.has_config():
            raise RunError(f"no run at {self.path} (no config.json)")
        try:
            saved = read_json(self.config)
        except (OSError, ValueError) as e:
            raise RunError(f"{self.config} cannot be read ({reason(e)}); the run folder is "
                           "left as it is") from None
        if not isinstance(saved, dict) or "config" not in saved:
            raise RunError(f"{self.config} is from an older brax-safe (no 'config' "
                           "section); it cannot be resumed or evaluated by this version")
        return saved

    def has_shield(self) -> bool:
        return os.path.isfile(os.path.join(self.shield_dir, "config.json"))

    def is_finished(self) -> bool:
        return os.path.isfile(self.summary)

    # -- the eval history ----------------------------------------------------

    def supersede_history_after(self, step: int) -> int:
        """Moves the eval rows after ``step`` (the checkpoint a resume restored) from
        ``metrics.jsonl`` to ``metrics.superseded.jsonl``, so the history continues from
        ``step`` with no duplicate; returns how many moved."""
        if not os.path.isfile(self.history_file):
            return 0
        with open(self.history_file) as f:
            lines = [line for line in f if line.strip()]
        keep, moved = [], []
        for line in lines:
            try:
                late = int(json.loads(line)["step"]) > step
            except (ValueError, KeyError, TypeError):
                late = False  # a line cut short by a kill: history() skips it
            (moved if late else keep).append(line if line.endswith("\n") else line + "\n")
        if moved:
            with open(self.file("metrics.superseded.jsonl"), "a") as f:
                f.writelines(moved)
            tmp = self.history_file + ".tmp"
            with open(tmp, "w") as f:
                f.writelines(keep)
            os.replace(tmp, self.history_file)
        return len(moved)

    def history(self) -> list[dict]:
        """The eval history (``metrics.jsonl``), one row per eval, step-sorted.

        Rows after the last checkpoint of a run that was killed and resumed
        are superseded by the resumed run's rows at the same steps; a line cut
        short by a kill is skipped.
        """
        rows: dict[int, dict] = {}
        if os.path.isfile(self.history_file):
            with open(self.history_file) as f:
                for line in f:
                    line = line.strip()
                    if not line:
                        continue
                    try:
                        r = json.loads(line)
                        rows[int(r["step"])] = r
                    except (json.JSONDecodeError, KeyError, TypeError, ValueError):
                        continue  # a line cut short by a kill
        return [rows[k] for k in sorted(rows)]

    def append_history(self, row: dict) -> None:
        """Adds one eval row; a torn last line (a kill mid-write) is ended first."""
        torn = False
        if os.path.isfile(self.history_file) and os.path.getsize(self.history_file):
            with open(self.history_file, "rb") as f:
                f.seek(-1, os.SEEK_END)
                torn = f.read(1) != b"\n"
        with open(self.history_file, "a") as f:
            f.write(("\n" if torn else "") + json.dumps(row) + "\n")

    # -- checkpoints ---------------------------------------------------------

    def checkpoint_path(self, step: int) -> str:
        """Where Brax's checkpoint of ``step`` goes (its own naming)."""
        return os.path.join(self.checkpoints_dir, f"{step:012d}")

    def checkpoints(self) -> list[tuple[int, str]]:
        """Complete checkpoints (their marker written), oldest first: ``[(step, path)]``;
        one set aside as unreadable (``<step>.unreadable``) is not one."""
        if not os.path.isdir(self.checkpoints_dir):
            return []
        out = []
        for name in os.listdir(self.checkpoints_dir):
            path = os.path.join(self.checkpoints_dir, name)
            if name.isdigit() and os.path.isfile(os.path.join(path, CHECKPOINT_META)):
                out.append((int(name), path))
        return sorted(out)

    def latest_checkpoint(self) -> tuple[int, str] | None:
        """``(step, path)`` of the newest complete checkpoint, or None (it may not read back:
        a resume restores through ``appo.restore_newest``)."""
        ckpts = self.checkpoints()
        return ckpts[-1] if ckpts else None

    def set_aside(self, step: int) -> str:
        """Renames an unreadable checkpoint (and its online shield) to ``*.unreadable``: kept
        for a look, no longer a resume point. Returns its new path."""
        path = self.checkpoint_path(step)
        new = f"{path}.unreadable"
        os.replace(path, new)
        online = self.online_state(step)
        if os.path.isfile(online):
            os.replace(online, online + ".unreadable")
        return new

    def mark_complete(self, step: int, meta: dict) -> None:
        """Writes a checkpoint's marker, last: only then does it count."""
        write_json(os.path.join(self.checkpoint_path(step), CHECKPOINT_META),
                   {"step": int(step), **meta})

    def discard_checkpoint(self, step: int) -> None:
        """Removes an incomplete checkpoint (one the NaN guard refused)."""
        import shutil

        shutil.rmtree(self.checkpoint_path(step), ignore_errors=True)

    # -- multi-host ------------------------------------------------------------

    @staticmethod
    def scratch(process_index: int) -> RunDir:
        """A private folder for a non-zero process of a multi-host run.

        Process 0 owns the run folder (Brax checkpoints and evaluates there
        only); the others work here.
        """
        import tempfile

        return RunDir(tempfile.mkdtemp(prefix=f"brax-safe-process{process_index}-"))


def new_run_dir(cfg) -> RunDir:
    """Where a new run of ``cfg`` (a ``RunConfig``) goes; refuses a folder that holds
    anything (RunError). Processes other than 0 work in a scratch folder."""
    import jax

    if jax.process_index() != 0:
        return RunDir.scratch(jax.process_index())
    path = cfg.run.run_dir or os.path.join("runs", default_name(
        cfg.env.maze, cfg.run.stage, cfg.shaping.shaping, cfg.run.seed))
    return RunDir(prepare(path, resume=False))


def write_json(path: str, data: dict) -> None:
    """Writes JSON atomically (temp file + rename): never a half-written file.

    Raises:
      RunWriteError: the write failed (a full disk); the file is as it was.
    """
    tmp = path + ".tmp"
    try:
        with open(tmp, "w") as f:
            json.dump(data, f, indent=2, default=_default)
            f.write("\n")
        os.replace(tmp, path)
    except OSError as e:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise RunWriteError(f"{path} could not be written ({reason(e)})") from None


def reason(e: BaseException) -> str:
    """An exception in a few words: its type and the first line of its message."""
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0][:200]}" if text else type(e).__name__


def read_json(path: str) -> dict:
    with open(path) as f:
        return json.load(f)


def _default(o):
    try:
        import numpy as np

        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
    except ImportError:
        pass
    if isinstance(o, tuple):
        return list(o)
    return str(o)


def command_line() -> str:
    """The command this process runs, as a user would type it again: ``python train.py ...``,
    or ``python -m <module> ...`` for a module run with ``-m`` (``python -m brax_safe``, a
    tool), whose ``sys.argv[0]`` is only the file's path."""
    import shlex

    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    if spec is not None and spec.name:
        head = ["-m", spec.name.removesuffix(".__main__")]
    else:
        head = [os.path.basename(sys.argv[0])]
    return "python " + " ".join(shlex.quote(a) for a in head + sys.argv[1:])
