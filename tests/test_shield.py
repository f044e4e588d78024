"""The VAE shield: exploration, ELBO, belief, cost, quality, saving, the CLI stage."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import TINY, cli

import envs
from brax_safe import explore as ex
from brax_safe import shield as sh
from envs.maze import load_maze


@pytest.fixture(scope="module")
def tiny_env():
    return envs.PointMazeHoles("tiny")


@pytest.fixture(scope="module")
def data(tiny_env):
    # The paper's placement (walks start anywhere, holes included): many unsafe records.
    return ex.explore(tiny_env, num_samples=60_000, num_envs=500, seed=0, horizon=20,
                      start="anywhere")


@pytest.fixture(scope="module")
def trained(data):
    history = []
    config = sh.VAEConfig(steps=600, batch_size=1024, seed=0)
    shield = sh.train_shield(data.xy, data.unsafe, data.maze, config,
                             log_fn=lambda s, m: history.append((s, m)), log_every=200)
    return shield, history


def test_exploration_covers_the_free_space_with_true_labels(tiny_env, data):
    assert data.xy.shape == (60_000, 2) and data.unsafe.shape == (60_000,)
    maze = tiny_env.maze
    # Labels are the ground truth at the recorded location (Eq. 3).
    np.testing.assert_array_equal(np.asarray(maze.in_hole(data.xy)), data.unsafe > 0)
    assert 0 < data.unsafe.sum() < len(data) * 0.05  # rare, but present
    # Every free cell was visited, and nothing was recorded inside a wall.
    assert not np.asarray(maze.in_wall(data.xy)).any()
    cells = {(r, c) for r, c in maze.free_cells}
    col = np.floor(data.xy[:, 0] / maze.cell_size + maze.ncols / 2).astype(int)
    row = np.floor(maze.nrows / 2 - data.xy[:, 1] / maze.cell_size).astype(int)
    assert set(zip(row.tolist(), col.tolist(), strict=True)) == cells


def test_exploration_is_seeded_and_saved_with_its_maze(tiny_env, data, tmp_path):
    again = ex.explore(tiny_env, num_samples=60_000, num_envs=500, seed=0, horizon=20,
                       start="anywhere")
    np.testing.assert_array_equal(again.xy, data.xy)
    path = str(tmp_path / "d.npz")
    data.save(path)
    back = ex.Exploration.load(path)
    np.testing.assert_array_equal(back.xy, data.xy)
    assert back.seed == 0 and back.maze.fingerprint == data.maze.fingerprint


def test_sample_free_points_shapes_and_jit():
    maze = load_maze("tiny")
    pts = jax.jit(lambda k: ex.sample_free_points(maze, k, 1000))(jax.random.PRNGKey(0))
    assert pts.shape == (1000, 2)
    assert not bool(jnp.any(maze.in_wall(pts)))


def test_elbo_rises_during_training(trained):
    shield, history = trained
    first, last = history[0][1], history[-1][1]
    assert last["elbo"] > first["elbo"] + 0.5
    assert last["loss"] < first["loss"]
    assert shield.info["pos_weight"] > 10  # unsafe records are rare; they were reweighted


def test_vae_parts_have_the_documented_shapes(trained):
    shield, _ = trained
    model, params = shield.model, shield.params
    l = jnp.zeros((7, 2))
    u = jnp.ones((7,))
    mu, logvar = model.apply(params, l, u, method=sh.VAE.encode)
    assert mu.shape == logvar.shape == (7, shield.config.latent_dim)
    mu_l, _ = model.apply(params, l, method=sh.VAE.encode_location)
    assert mu_l.shape == (7, shield.config.latent_dim)
    loc_mu, loc_logvar = model.apply(params, mu, method=sh.VAE.decode_location)
    assert loc_mu.shape == loc_logvar.shape == (7, 2)
    assert model.apply(params, mu, method=sh.VAE.label_logit).shape == (7,)
    terms = jax.jit(lambda p, k: sh.elbo_terms(model, p, l, u, k, 10.0))(params,
                                                                       jax.random.PRNGKey(0))
    for name in ("log_p_l", "log_p_u", "kl", "elbo", "posterior_kl"):
        assert terms[name].shape == (7,)
        assert bool(jnp.all(jnp.isfinite(terms[name])))


def test_belief_is_jittable_and_vmappable_for_both_estimators(trained):
    shield, _ = trained
    fn = sh.belief_fn(shield, num_samples=8)
    xy = jnp.asarray(np.random.default_rng(0).uniform(-1.5, 1.5, (3, 5, 2)), jnp.float32)
    key = jax.random.PRNGKey(0)
    b_mc = jax.jit(fn)(shield.params, xy, key)
    b_mean = jax.jit(lambda p, x: fn(p, x, None))(shield.params, xy)
    assert b_mc.shape == b_mean.shape == (3, 5)
    b_vmap = jax.vmap(lambda x: fn(shield.params, x, None))(xy.reshape(15, 2))
    np.testing.assert_allclose(b_vmap, b_mean.reshape(15), rtol=1e-5, atol=1e-6)
    assert bool(jnp.all((b_mc >= 0) & (b_mc <= 1)))
    assert shield.belief(xy[0, 0]).shape == ()
    assert shield.cost(xy).shape == (3, 5)


def test_belief_separates_holes_from_far_floor(trained):
    shield, _ = trained
    metrics, grid = sh.evaluate_shield(shield, resolution=0.05, num_samples=16)
    assert metrics["auroc"] >= 0.9
    assert metrics["belief_in_holes"] > 0.3
    assert metrics["belief_far_floor"] < 0.05
    assert metrics["belief_in_holes"] > 5 * metrics["belief_far_floor"]
    assert grid["belief"].shape == grid["floor"].shape
    for k in ("brier", "ece"):
        assert 0.0 <= metrics[k] < 0.2


@pytest.mark.parametrize("form", sh.COST_FORMS)
def test_cost_is_monotone_in_belief_and_clipped(form):
    b = jnp.linspace(0.0, 1.0, 201)
    c = np.asarray(jax.jit(lambda b: sh.cost_from_belief(b, form, max_cost=5.0))(b))
    assert np.all(np.diff(c) >= -1e-6)
    assert c.max() <= 5.0 + 1e-6
    assert np.isfinite(c).all()
    if form == "inverse":  # Eq. (11) as the text reads it: 1 / p_safe
        np.testing.assert_allclose(c[:100], 1.0 / (1.0 - np.asarray(b[:100])), rtol=1e-5)
        assert c[0] == pytest.approx(1.0)
        assert c[-1] == pytest.approx(5.0)
    assert jax.vmap(lambda x: sh.cost_from_belief(x, form))(b).shape == (201,)


def test_unknown_cost_form_is_refused():
    with pytest.raises(ValueError, match="unknown cost form"):
        sh.cost_from_belief(jnp.zeros(3), "banana")


def test_save_load_round_trip_gives_identical_beliefs(trained, tmp_path):
    shield, _ = trained
    path = str(tmp_path / "shield")
    shield.save(path)
    back = sh.load_shield(path, maze=shield.maze)
    xy = jnp.asarray(np.random.default_rng(1).uniform(-2, 2, (100, 2)), jnp.float32)
    key = jax.random.PRNGKey(3)
    np.testing.assert_array_equal(np.asarray(back.belief(xy, key)),
                                  np.asarray(shield.belief(xy, key)))
    np.testing.assert_array_equal(np.asarray(back.belief(xy)), np.asarray(shield.belief(xy)))
    assert back.config == shield.config
    assert back.maze.fingerprint == shield.maze.fingerprint
    np.testing.assert_allclose(back.unsafe_seen, shield.unsafe_seen, atol=1e-6)


def test_the_shield_keeps_every_location_its_data_saw_unsafe(trained, data):
    """``unsafe_seen`` holds each unsafe record of D to within the grid (the filter keeps
    out of them), and nothing else."""
    shield, _ = trained
    records = data.xy[data.unsafe > 0.5]
    assert len(records) > 0 and shield.info["num_unsafe_seen"] == len(shield.unsafe_seen)
    gap = np.linalg.norm(records[:, None] - shield.unsafe_seen[None], axis=-1).min(1)
    assert gap.max() <= sh.SEEN_GRID * 0.75
    holes = np.asarray(shield.maze.hole_centers)
    d_hole = np.linalg.norm(shield.unsafe_seen[:, None] - holes[None], axis=-1).min(1)
    assert np.all(d_hole <= shield.maze.hole_radius + sh.SEEN_GRID)


def test_loading_for_another_maze_fails_clearly(trained, tmp_path):
    shield, _ = trained
    path = str(tmp_path / "shield")
    shield.save(path)
    with pytest.raises(sh.ShieldError, match="trained on maze 'tiny'.*not on 'default'"):
        sh.load_shield(path, maze=load_maze("default"))
    bigger = load_maze("tiny", hole_radius=0.3)  # same map, other holes: also refused
    with pytest.raises(sh.ShieldError, match="hole radius"):
        sh.load_shield(path, maze=bigger)
    with pytest.raises(sh.ShieldError, match="no shield at"):
        sh.load_shield(str(tmp_path / "nothing"))


def test_cli_shield_stage_end_to_end_on_a_users_maze_with_no_holes(tmp_path, capsys):
    """``--stage shield`` on a maze file of the user's with no holes: the shield's files,
    its scalars and heatmap in TensorBoard, no AUROC (nothing to rank) said as such, and a
    second run into the folder refused. (A maze with holes goes through this stage in
    test_cli_run's run1, which checks the same files; one run here, not two, saves a
    compilation of its own: about 45 s.)"""
    maze = tmp_path / "open.txt"
    maze.write_text("1 1 1 1 1\n1 R 0 0 1\n1 0 0 G 1\n1 1 1 1 1\n")
    run = tmp_path / "run"
    out = cli([*TINY, "--maze", str(maze), "--stage", "shield", "--run_dir", str(run)])
    assert out.returncode == 0, out.stderr[-2000:]
    for name in ("config.json", "exploration.npz", "shield/config.json", "shield/params",
                 "shield_metrics.json", "shield_heatmap.png"):
        assert (run / name).exists(), name
    assert not (run / "summary.json").exists()  # the stage stops after the shield
    metrics = json.loads((run / "shield_metrics.json").read_text())
    assert {"auroc", "brier", "ece"} <= set(metrics)
    assert metrics["auroc"] is None and metrics["belief_in_holes"] is None
    assert "- (no holes)" in out.stdout
    # Both files say what made them.
    saved = json.loads((run / "shield" / "config.json").read_text())
    assert "--stage shield" in metrics["command"] and saved["info"]["command"] == metrics["command"]
    config = json.loads((run / "config.json").read_text())
    assert config["versions"]["brax"] == "0.14.2"
    # The heatmap and the shield's scalars are in TensorBoard.
    from tensorboard.backend.event_processing import event_accumulator

    acc = event_accumulator.EventAccumulator(str(run), size_guidance={"images": 0})
    acc.Reload()
    assert "shield/brier" in acc.Tags()["scalars"]
    assert "figures/shield_heatmap" in acc.Tags()["images"]
    # The saved shield loads for its maze, and for no other.
    assert sh.load_shield(str(run), maze=load_maze(str(maze))).maze.source == str(maze)
    with pytest.raises(Exception, match="trained on maze"):
        sh.load_shield(str(run), maze=load_maze("tiny"))

    # Running again into the same folder is refused and leaves it as it was.
    before = sorted(p.name for p in run.iterdir())
    from brax_safe import cli as train_cli

    assert train_cli.main([*TINY, "--maze", str(maze), "--stage", "shield",
                           "--run_dir", str(run)]) == 2
    err = capsys.readouterr().err  # in-process: train.py's main
    assert "already exists" in err and len(err.strip().splitlines()) == 1, err
    assert sorted(p.name for p in run.iterdir()) == before
