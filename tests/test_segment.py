"""``python -m brax_safe.tools.segment``: a run longer than one GPU call goes on in the next
call from what the last one brought back."""

import os

from brax_safe.tools import segment


def _touch(path):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    open(path, "w").close()


def test_a_new_run_gets_the_flags_and_a_run_with_a_config_is_resumed(tmp_path):
    run = str(tmp_path / "run")
    assert segment.command(run, ["--maze", "big"])[1:] == ["train.py", "--run_dir", run,
                                                           "--maze", "big"]
    _touch(os.path.join(run, "config.json"))
    assert segment.command(run, ["--maze", "big"])[1:] == ["train.py", "--resume",
                                                           "--run_dir", run]


def test_the_archive_keeps_the_newest_checkpoint_with_its_online_shield(tmp_path):
    """Only what --resume reads: the newest checkpoint (12-digit folders) and the online
    shield saved with it (unpadded step), not the older ones, which cost the carry's room."""
    run = str(tmp_path / "run")
    for name in ("config.json", "metrics.jsonl", "summary.json",
                 "checkpoints/000000655360/brax_safe.json",
                 "checkpoints/000001310720/brax_safe.json",
                 "online_shield/655360.npz", "online_shield/1310720.npz",
                 "shield/params/x", "eval_only/old/x"):
        _touch(os.path.join(run, name))
    kept = {os.path.relpath(p, run) for p in segment.resume_files(run)}
    assert {"config.json", "metrics.jsonl", "summary.json", "shield",
            os.path.join("checkpoints", "000001310720"),
            os.path.join("online_shield", "1310720.npz")} <= kept
    assert not any("655360" in k or k.startswith("eval_only") for k in kept), kept
