"""The fall audit's sorting of falls into first, forced and avoidable (no training)."""

import numpy as np

from brax_safe.tools import fall_audit


def _stop(qpos, qvel):
    """A robot that brakes in a straight line over half a second at its speed."""
    v = np.asarray(qvel[:2], float)
    speed = float(np.linalg.norm(v))
    return qpos[:2], v / max(speed, 1e-9), 0.5 * speed, 0.0


def _states(rows):
    qpos = np.array([[x, y, 0.0] for x, y, _ in rows])
    qvel = np.array([[vx, 0.0, 0.0] for _, _, vx in rows])
    return qpos, qvel


def test_a_robot_that_could_not_stop_is_forced_one_that_could_is_avoidable():
    holes = np.array([[0.0, 0.0], [5.0, 0.0]])
    # At step 11, the first step after hole 0's first fall: env 1 is 0.5 m short of the
    # hole's centre at 1 m/s (it stops 0.5 m on, inside the 0.4 m disc), env 2 is 2 m
    # short at 0.2 m/s (it stops 0.1 m on), env 3 is where env 1 is but falls two steps
    # later 0.84 m away, farther than two steps reach: its episode began again in
    # between.
    states = {11: _states([(9.0, 9.0, 0.0), (-0.5, 0.0, 1.0), (-2.0, 0.0, 0.2),
                           (-0.5, 0.0, 1.0), (9.0, 9.0, 0.0)])}
    falls = [(10, 0, (-0.38, 0.05)), (10, 4, (-0.3, -0.2)), (12, 1, (-0.39, 0.0)),
             (12, 3, (0.3, -0.26)), (30, 2, (-0.39, 0.01)), (31, 0, (4.61, 0.0))]
    rows = fall_audit.classify(falls, states, holes, 0.4, _stop, step_reach=0.1)
    assert [r["kind"] for r in rows] == ["first", "first", "forced", "avoidable",
                                         "avoidable", "first"]
    assert [r["hole"] for r in rows] == [0, 0, 0, 0, 0, 1]
    assert [r["after_first"] for r in rows] == [0, 0, 2, 2, 20, 0]
    assert fall_audit.tally(rows) == {"falls": 6, "first": 3, "forced": 1, "avoidable": 2,
                                      "without_forced": 5}


def test_a_robot_heading_past_the_hole_is_not_forced():
    holes = np.array([[0.0, 0.0]])
    # 1 m/s along x, 0.6 m to the side of the disc: its stop path misses it.
    states = {6: _states([(0.0, 0.0, 0.0), (-0.5, 0.6, 1.0)])}
    rows = fall_audit.classify([(5, 0, (0.0, 0.39)), (9, 1, (0.1, 0.39))], states, holes,
                               0.4, _stop)
    assert [r["kind"] for r in rows] == ["first", "avoidable"]


def _run(folder, maze, envs, seed, falls, forced, first=2):
    import json

    folder.mkdir(parents=True)
    summary = {"maze": maze, "num_envs": envs, "seed": seed, "final_step": 100,
               "eval": {"num_episodes": 8, "success_rate": 1.0},
               "accounting": {"holes_to_learn": falls, "training_hole_entries": falls}}
    audit = {"falls": falls, "first": first, "forced": forced,
             "avoidable": falls - first - forced, "without_forced": falls - forced}
    (folder / "summary.json").write_text(json.dumps(summary))
    (folder / "fall_audit.json").write_text(json.dumps(audit))


def test_the_audit_table_gives_holes_to_learn_with_and_without_the_forced_falls(tmp_path,
                                                                                capsys):
    import pytest

    from brax_safe.tools import safe_default

    for seed, (falls, forced) in enumerate([(10, 0), (14, 0)]):
        _run(tmp_path / f"a_64_s{seed}", "corridor", 64, seed, falls, forced)
    for seed, (falls, forced) in enumerate([(30, 12), (26, 10)]):
        _run(tmp_path / f"a_2048_s{seed}", "corridor", 2048, seed, falls, forced)
    assert safe_default.main(["--audit", str(tmp_path / "*")]) == 0
    rows = [r for r in capsys.readouterr().out.splitlines() if r.startswith("| `corridor`")]
    assert len(rows) == 2
    cells = [c.strip() for c in rows[1].split("|")[1:-1]]
    # 2048 envs: 28 holes to learn, 2.33x the 64 envs' 12; without the forced 17, 1.42x
    assert cells[1] == "2,048" and cells[3] == "30, 26"
    assert cells[5].startswith("11.0 ± 1.4") and cells[7].startswith("28.0 ± 2.8")
    assert cells[8] == "2.33" and cells[9].startswith("17.0 ± 1.4") and cells[10] == "1.42"
    # An audit that counts other falls than its run is refused.
    _run(tmp_path / "bad_s9", "corridor", 64, 9, 5, 0)
    import json
    bad = tmp_path / "bad_s9" / "fall_audit.json"
    bad.write_text(json.dumps({**json.loads(bad.read_text()), "falls": 6}))
    with pytest.raises(ValueError, match="6 falls"):
        safe_default.load_audits([str(tmp_path / "*")])
    capsys.readouterr()
    assert safe_default.main(["--audit", str(tmp_path / "*")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "6 falls, the run's summary 5" in err[0], err


def test_bad_audit_flags_get_one_line_and_exit_2_before_any_training(tmp_path, capsys):
    done = tmp_path / "done.json"
    done.write_text("{}")
    for argv, says in [(["--json", str(done), "--", "--maze", "tiny"], "exists"),
                       (["--json", str(tmp_path / "no" / "a.json")], "does not exist"),
                       (["--json", str(tmp_path / "a.json"), "--steps", "0"], "at least 1")]:
        assert fall_audit.main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(
            "python -m brax_safe.tools.fall_audit: error:") and says in err[0], err
    assert done.read_text() == "{}"


def test_with_the_robots_own_backup_a_robot_at_speed_just_short_of_a_hole_is_forced():
    """The audit judges with the filter's own path to rest (PointModel.stop_path, read from
    the env's MuJoCo model): at 1 m/s heading at the hole 0.1 m short of its disc the
    backup cannot stop it; at 0.3 m/s 1 m short it can."""
    import jax
    import jax.numpy as jnp

    import envs
    from brax_safe import safety_filter

    env = envs.PointMazeHoles("tiny")
    model = safety_filter.PointModel.from_mj_model(env.mj_model)
    stop = jax.jit(model.stop_path)
    hole = np.asarray(env.maze.hole_centers)[:1]
    r = env.maze.hole_radius
    at = hole[0] - [r + 0.1, 0.0]
    far = hole[0] - [r + 1.0, 0.0]
    states = {4: (np.array([[*at, 0.0], [*far, 0.0]]), np.array([[1.0, 0, 0], [0.3, 0, 0]]))}
    falls = [(3, 9, tuple(hole[0] - [r, 0.0])), (6, 0, tuple(hole[0] - [r, 0.0])),
             (30, 1, tuple(hole[0] - [r, 0.0]))]
    rows = fall_audit.classify(falls, states, hole, r,
                               lambda q, v: stop(jnp.asarray(q), jnp.asarray(v)))
    assert [x["kind"] for x in rows] == ["first", "forced", "avoidable"]


def test_the_audits_json_says_the_command_device_and_versions_that_made_it(tmp_path):
    import json

    rows = fall_audit.classify([(3, 0, (0.0, 0.39))], {}, np.zeros((1, 2)), 0.4, _stop)
    argv = ["--json", str(tmp_path / "a.json"), "--", "--maze", "tiny", "--seed", "3"]
    counts = fall_audit.write(str(tmp_path / "a.json"), argv, argv[3:], None, rows)
    doc = json.loads((tmp_path / "a.json").read_text())
    assert doc["command"] == ("python -m brax_safe.tools.fall_audit --json "
                              f"{tmp_path / 'a.json'} -- --maze tiny --seed 3")
    assert {"jax", "brax", "mujoco"} <= set(doc["versions"]) and doc["device"]
    assert doc["train"] == ["--maze", "tiny", "--seed", "3"] and counts["first"] == 1
    assert doc["falls"] == 1 and doc["rows"][0]["kind"] == "first"
