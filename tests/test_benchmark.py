"""The benchmark command's table and JSON (tiny sizes; nothing here is timed)."""

import json

from brax_safe import benchmark


def test_benchmark_writes_env_and_vae_hook_rows_with_device_and_versions(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert benchmark.main(["--what", "env", "env_vae", "--num_envs", "4", "--steps", "5",
                           "--maze", "tiny", "--json", str(out)]) == 0
    table = capsys.readouterr().out
    assert "device:" in table and "env_vae" in table
    doc = json.loads(out.read_text())
    assert {"jax", "brax", "mujoco"} <= set(doc["versions"])
    assert doc["command"].startswith("python -m brax_safe.benchmark --what env env_vae")
    rows = {r["what"]: r for r in doc["rows"]}
    assert set(rows) == {"env", "env_vae"}, doc["rows"]
    for r in rows.values():
        assert "error" not in r, r
        assert r["num_envs"] == 4 and r["steps_per_s"] > 0 and r["compile_s"] >= 0
