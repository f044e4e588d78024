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


def test_the_archive_also_keeps_the_checkpoint_the_run_would_hand_over(tmp_path):
    """Where an older checkpoint had the best periodic eval (``--policy_checkpoint best``),
    the archive keeps it and its shield beside the newest, so that the last segment's final
    eval finds it; the others stay behind."""
    import json

    run = str(tmp_path / "run")
    for step in (655360, 1310720, 1966080):
        _touch(os.path.join(run, f"checkpoints/{step:012d}/brax_safe.json"))
        _touch(os.path.join(run, f"online_shield/{step}.npz"))
    with open(os.path.join(run, "metrics.jsonl"), "w") as f:
        for step, success in ((0, 0.0), (655360, 0.5), (1310720, 0.97), (1966080, 0.8)):
            f.write(json.dumps({"step": step, "eval/success_rate": success,
                                "eval/episode_cost": 0.0}) + "\n")
    kept = {os.path.relpath(p, run) for p in segment.resume_files(run)}
    assert {os.path.join("checkpoints", "000001310720"), os.path.join("online_shield",
            "1310720.npz"), os.path.join("checkpoints", "000001966080")} <= kept
    assert not any("655360" in k for k in kept), kept
