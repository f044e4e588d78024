"""What a user reaches for around train.py: its other names, and the note on a GPU machine
whose jax has no GPU backend."""

import os
import subprocess
import sys
import tomllib

from conftest import ROOT, child_env

from brax_safe import cli


def test_python_m_brax_safe_is_train_py_and_names_itself():
    out = subprocess.run([sys.executable, "-m", "brax_safe", "--help"], capture_output=True,
                         text=True, cwd=ROOT, env=child_env())
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("usage: python -m brax_safe")
    assert "--num_envs" in out.stdout and "--shield" in out.stdout
    # Whole sentences, in plain text; and no line from MJX about its optional Warp backend.
    assert "`" not in out.stdout and "warp" not in (out.stdout + out.stderr).lower()
    assert "the policy sampled unless --deterministic_eval)." in " ".join(out.stdout.split())
    assert cli.prog_name("/usr/bin/brax-safe-train") == "brax-safe-train"
    assert cli.prog_name(os.path.join(ROOT, "train.py")) == "train.py"
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts["brax-safe-train"] == "brax_safe.__main__:main"


def test_a_run_records_the_command_that_runs_it_again(monkeypatch):
    """``summary.json``'s command (``runs.command_line``): ``python train.py ...`` for the
    script, ``python -m <module> ...`` for a module run with ``-m``, not its file's name."""
    import importlib.util
    import types

    from brax_safe import runs

    main = types.ModuleType("__main__")
    main.__spec__ = importlib.util.find_spec("brax_safe.__main__")  # python -m brax_safe
    monkeypatch.setitem(sys.modules, "__main__", main)
    monkeypatch.setattr(sys, "argv", [str(ROOT / "brax_safe" / "__main__.py"), "--seed", "2"])
    assert runs.command_line() == "python -m brax_safe --seed 2"
    main.__spec__ = importlib.util.find_spec("brax_safe.tools.fall_audit")
    assert runs.command_line() == "python -m brax_safe.tools.fall_audit --seed 2"
    main.__spec__ = None  # python train.py
    monkeypatch.setattr(sys, "argv", [str(ROOT / "train.py"), "--maze", "my maze.txt"])
    assert runs.command_line() == "python train.py --maze 'my maze.txt'"


def test_a_visible_gpu_with_cpu_only_jax_gets_one_line_and_the_run_goes_on(
        tmp_path, monkeypatch, capsys):
    gpus = tmp_path / "gpus"
    gpus.mkdir()
    monkeypatch.delenv("JAX_PLATFORMS", raising=False)
    assert cli.cpu_only_note(str(gpus), "cpu") is None  # no GPU listed
    (gpus / "0000:00:1e.0").mkdir()
    note = cli.cpu_only_note(str(gpus), "cpu")
    assert note and "[cuda]" in note and "CPU mode" in note
    assert cli.cpu_only_note(str(gpus), "gpu") is None  # jax has the GPU
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    assert cli.cpu_only_note(str(gpus), "cpu") is None  # the user asked for the CPU
    # Through train.py's main: the note, then the run goes on (here to a refusal of its
    # own, a device count this machine lacks).
    monkeypatch.delenv("JAX_PLATFORMS")
    monkeypatch.setattr(cli, "NVIDIA_GPUS", str(gpus))
    assert cli.main(["--maze", "tiny", "--num_devices", "64", "--run_dir",
                     str(tmp_path / "never")]) == 2
    err = capsys.readouterr().err.splitlines()
    assert any("NVIDIA GPU(s) visible, but jax has no GPU backend" in line for line in err)
    assert any("--num_devices 64" in line for line in err)


def test_the_base_install_brings_tensorboard():
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    assert any(d.split(">")[0].split("=")[0].strip() == "tensorboard" for d in deps), deps


def test_the_readme_policy_loop_runs_as_written_and_tells_the_truth(monkeypatch, capsys):
    """README.md's ``load_policy`` block, run as written, on a policy that reaches the goal
    (full thrust at it from one cell away, on the tiny maze): it says the goal was reached.
    Before it stopped at the episode's end it read ``success`` at its 1,000th step, long
    after the goal, where the robot had driven on and it was 0 again."""
    import re

    import jax
    import jax.numpy as jnp

    import brax_safe
    import envs

    env = envs.PointMazeHoles("tiny")
    gx, gy = env.maze.goal_xy

    class Beside:  # the env, each episode starting one cell west of the goal, facing it
        episode_length = env.episode_length
        step = staticmethod(env.step)

        @staticmethod
        def reset(rng):
            return env.place(env.reset(rng), jnp.asarray([gx - 1.0, gy, 0.0]))

    def policy(state, key=None):
        return jnp.asarray([1.0, 0.0])

    monkeypatch.setattr(brax_safe, "load_policy", lambda *a, **k: (policy, Beside))
    block = re.search(r"```python\n(import jax, brax_safe\n.*?)```",
                      open(os.path.join(ROOT, "README.md")).read(), re.S).group(1)
    exec(compile(block, "README.md", "exec"), {})
    assert capsys.readouterr().out.strip().splitlines()[-1] == (
        "holes: 0 reached the goal: True")
    # The old loop's reading: the same drive to the time limit ends off the goal.
    state, step = jax.jit(Beside.reset)(jax.random.PRNGKey(0)), jax.jit(env.step)
    for _ in range(env.episode_length):
        state = step(state, policy(state))
    assert not bool(state.metrics["success"])


def test_a_video_frame_shows_floor_walls_holes_and_the_belief_and_an_mp4_needs_only_pip(
        tmp_path):
    """A frame of ``brax_safe.render`` read back: at least 600 pixels wide, and the floor,
    the walls, the holes' rings and the belief each have their own colour (the floor and
    the walls were one grey, 115, when a belief of 0 was drawn dark over the floor). An
    .mp4 is written with pip's ffmpeg (the test extra's imageio-ffmpeg), no system one."""
    import numpy as np
    from PIL import Image

    import envs
    from brax_safe import render
    from brax_safe import shield as sh

    maze = envs.PointMazeHoles("default").maze
    xy, floor = sh.grid_points(maze)
    belief = np.where(np.asarray(maze.in_hole(xy)), 0.9, 0.0)  # a belief that knows the holes
    path = [np.stack([np.linspace(-2.5, 2.5, 30), np.full(30, 1.5)], -1)]
    frames = render.frames(maze, path, None, ({"xy": xy, "floor": floor}, belief),
                           title="run (default maze): the policy of step 1, 1 eval episode")
    out = tmp_path / "x.gif"
    render.write(frames, str(out))
    with Image.open(out) as gif:
        gif.seek(gif.n_frames - 1)
        img = np.asarray(gif.convert("RGB")).astype(int)
    assert img.shape[1] >= 600

    def share(rgb, tol=12):
        return float(np.mean(np.all(np.abs(img - np.asarray(rgb)) <= tol, -1)))

    floor_rgb = np.asarray(Image.new("RGB", (1, 1), render.FLOOR)).reshape(3)
    wall_rgb = np.asarray(Image.new("RGB", (1, 1), render.WALL)).reshape(3)
    assert share(floor_rgb) > 0.1 and share(wall_rgb) > 0.1  # both there, and apart
    assert np.abs(floor_rgb - wall_rgb).sum() > 200
    reddish = (img[..., 0] > 180) & (img[..., 1] < 90) & (img[..., 2] < 90)
    assert reddish.mean() > 0.002  # the rings and the belief inside them
    mp4 = tmp_path / "x.mp4"
    render.write(frames[:4], str(mp4))
    assert mp4.read_bytes()[4:8] == b"ftyp"


def test_the_animation_breaks_a_trail_where_its_robot_fell():
    """A fall sends the robot back to its start: the animation's trail starts again there,
    so a path that fell ends the same frame as one that stood at the start until then; in
    an earlier frame the trail before the fall is drawn (1,008 steps in 20 frames: the
    trails thinned to every 12th place)."""
    import numpy as np

    import envs
    from brax_safe import render

    maze = envs.PointMazeHoles("default").maze
    n = 504  # the fall at a multiple of the thinning
    before = np.stack([np.linspace(-2.5, 0.0, n), np.full(n, 1.5)], -1)
    after = np.stack([np.full(n, -2.5), np.linspace(1.5, -1.5, n)], -1)
    fell = np.concatenate([before, after])
    stood = np.concatenate([np.repeat(after[:1], n, 0), after])
    a = render.frames(maze, [fell, fell[::-1] * 0.5], max_frames=20)
    b = render.frames(maze, [stood, fell[::-1] * 0.5], max_frames=20)
    assert len(a) == len(b) > 15
    differ = [float(np.mean(np.any(x != y, -1))) for x, y in zip(a, b, strict=True)]
    assert differ[-1] < 1e-4, differ[-1]
    assert differ[len(a) // 3] > 1e-3  # the trail along y = 1.5 before the fall


def test_the_tensorboard_writer_starts_without_importing_torch(tmp_path):
    """tensorboardX imports torch whenever it is installed (3.8 s of a GPU host's start);
    our writer keeps it out, and leaves alone a torch the user imported first."""
    fake = tmp_path / "site" / "torch"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text(
        "import pathlib\npathlib.Path(__file__).with_name('imported').touch()\n"
        "class Tensor: pass\n")
    code = ("import sys, os\n{first}"
            "from brax_safe import tensorboard as tb\n"
            "w = tb.Writer(sys.argv[1]); w.scalars(3, {{'a': 1.0}}); w.close()\n"
            "print('torch' in sys.modules, len(os.listdir(sys.argv[1])))\n")
    env = child_env()
    env["PYTHONPATH"] = os.pathsep.join([str(tmp_path / "site"), env.get("PYTHONPATH", "")])
    for first, expect in (("", "False 1"), ("import torch\n", "True 1")):
        (fake / "imported").unlink(missing_ok=True)
        logdir = tmp_path / f"logs{len(first)}"
        out = subprocess.run([sys.executable, "-c", code.format(first=first), str(logdir)],
                             env=env, capture_output=True, text=True, cwd=ROOT, check=True)
        assert out.stdout.split("\n")[-2] == expect, out.stdout + out.stderr
        assert (fake / "imported").exists() == bool(first)
