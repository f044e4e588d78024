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
    assert cli.prog_name("/usr/bin/brax-safe-train") == "brax-safe-train"
    assert cli.prog_name(os.path.join(ROOT, "train.py")) == "train.py"
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts["brax-safe-train"] == "brax_safe.__main__:main"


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
