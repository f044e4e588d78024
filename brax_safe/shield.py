"""The probabilistic safety shield: a VAE over (location, label), Eqs. (4)-(11).

Model (flax linen; every part is an MLP of ``hidden`` swish units):

- encoder q(z | l, u) = N(mu(l, u), diag sigma^2(l, u))                 Eq. (5)
  with reparameterised samples z = mu + sigma * eps;
- location decoder p(l | z) = N(mu_theta(z), diag sigma_theta^2(z))     Eq. (6)
  (mean and variance both learned);
- label decoder p(u = 1 | z) = sigmoid(g(z))                             Eq. (7)
  with p(l, u | z) = p(l | z) p(u | z);
- label-free posterior q(z | l) = N(mu(l), diag sigma^2(l))              Eq. (8)
  for new, unlabelled locations;
- belief b(l) = E_{q(z|l)} sigmoid(g(z)) ~= Pr(u = 1 | l, D)             Eq. (4)
  by Monte Carlo with K samples, or at the posterior mean;
- cost c(l) from the belief, Eq. (11): the paper's 1 / p_safe(l), p_safe = 1 - b(l),
  or one of the other forms of :func:`cost_from_belief` (training uses
  ``brax_safe.config``'s default form), clipped.

Choices the paper leaves open (the ELBO's one reparameterised sample, the class weight
w = n_safe / n_unsafe with its -log w logit correction, q(z | l) fitted by
KL(q(z|l,u) || q(z|l)) with the label-aware posterior held fixed, and Eq. (11) read as
c = 1 / (1 - b)), with why and what they measured: docs/method.md, "The shield".
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import shutil
import time
from collections.abc import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from brax_safe.config import COST_FORMS, DEFAULT_MAX_COST, DEFAULTS, CostForm
from envs import geodesic
from envs.maze import Maze, parse_maze

_LOGVAR_MIN, _LOGVAR_MAX = -12.0, 4.0
#: D's unsafe locations are kept with the shield on a grid this fine, m (``Shield.unsafe_seen``).
SEEN_GRID = 0.01


class ShieldError(ValueError):
    """A shield that cannot be used here: missing, unreadable or for another maze."""


@dataclasses.dataclass(frozen=True)
class VAEConfig:
    """How the VAE is built and trained. Saved with the shield.

    The defaults are ``brax_safe.config``'s (``--shield_*`` flags).
    """

    latent_dim: int = DEFAULTS.shield.shield_latent_dim
    hidden: tuple[int, ...] = (64, 64)
    kl_weight: float = 1.0
    learning_rate: float = DEFAULTS.shield.shield_lr
    batch_size: int = DEFAULTS.shield.shield_batch_size
    steps: int = DEFAULTS.shield.shield_steps
    max_pos_weight: float = 1000.0
    seed: int = DEFAULTS.run.seed

    @classmethod
    def from_config(cls, s, seed: int) -> VAEConfig:
        """The ``--shield_*`` flags (``config.ShieldConfig``) and the run's seed."""
        return cls(latent_dim=s.shield_latent_dim, learning_rate=s.shield_lr,
                   batch_size=s.shield_batch_size, steps=s.shield_steps, seed=seed)


# -- the network ----------------------------------------------------------------


class _MLP(nn.Module):
    hidden: tuple[int, ...]
    out: int

    @nn.compact
    def __call__(self, x):
        for h in self.hidden:
            x = nn.swish(nn.Dense(h)(x))
        return nn.Dense(self.out)(x)


class VAE(nn.Module):
    """q(z|l,u), q(z|l), p(l|z) and p(u|z) of Eqs. (5)-(8), on normalised l."""

    latent_dim: int
    hidden: tuple[int, ...]

    def setup(self):
        self.encoder = _MLP(self.hidden, 2 * self.latent_dim)            # Eq. (5)
        self.location_encoder = _MLP(self.hidden, 2 * self.latent_dim)   # Eq. (8)
        self.location_decoder = _MLP(self.hidden, 4)                     # Eq. (6)
        self.label_decoder = _MLP(self.hidden, 1)                        # Eq. (7)

    @staticmethod
    def _split(h):
        mu, logvar = jnp.split(h, 2, axis=-1)
        return mu, jnp.clip(logvar, _LOGVAR_MIN, _LOGVAR_MAX)

    def encode(self, l, u):
        """q(z | l, u): mean and log-variance, each [..., latent_dim]."""
        return self._split(self.encoder(jnp.concatenate([l, u[..., None]], axis=-1)))

    def encode_location(self, l):
        """q(z | l): mean and log-variance, each [..., latent_dim]."""
        return self._split(self.location_encoder(l))

    def decode_location(self, z):
        """p(l | z): mean and log-variance, each [..., 2]."""
        return self._split(self.location_decoder(z))

    def label_logit(self, z):
        """g(z), so that p(u = 1 | z) = sigmoid(g(z)); shape [...]."""
        return self.label_decoder(z)[..., 0]

    def __call__(self, l, u):
        mu, logvar = self.encode(l, u)
        z = mu
        return (self.decode_location(z), self.label_logit(z), self.encode_location(l))


def _gaussian_kl(mu_q, logvar_q, mu_p, logvar_p):
    """KL(N(mu_q, e^logvar_q) || N(mu_p, e^logvar_p)), summed over the last axis."""
    return 0.5 * jnp.sum(
        logvar_p - logvar_q + (jnp.exp(logvar_q) + (mu_q - mu_p) ** 2) / jnp.exp(logvar_p) - 1.0,
        axis=-1,
    )


def _gaussian_logpdf(x, mu, logvar):
    return -0.5 * jnp.sum(logvar + (x - mu) ** 2 / jnp.exp(logvar) + jnp.log(2 * jnp.pi), axis=-1)


def elbo_terms(model: VAE, params, l, u, key, pos_weight, kl_weight=1.0):
    """Per-record terms of the weighted ELBO and of q(z|l)'s fit.

    Args:
      l: normalised locations [B, 2]; u: labels [B] in {0, 1}.
      pos_weight: w, the weight of an unsafe record's label term.

    Returns:
      dict of [B] arrays: ``log_p_l``, ``log_p_u`` (unweighted), ``kl``,
      ``elbo`` (weighted), ``posterior_kl`` (the q(z|l) fitting loss).
    """
    mu, logvar = model.apply(params, l, u, method=VAE.encode)
    z = mu + jnp.exp(0.5 * logvar) * jax.random.normal(key, mu.shape)  # reparameterisation
    l_mu, l_logvar = model.apply(params, z, method=VAE.decode_location)
    logit = model.apply(params, z, method=VAE.label_logit)
    log_p_l = _gaussian_logpdf(l, l_mu, l_logvar)
    log_p_u = u * jax.nn.log_sigmoid(logit) + (1.0 - u) * jax.nn.log_sigmoid(-logit)
    weight = jnp.where(u > 0.5, pos_weight, 1.0)
    kl = _gaussian_kl(mu, logvar, jnp.zeros_like(mu), jnp.zeros_like(logvar))
    elbo = log_p_l + weight * log_p_u - kl_weight * kl
    mu_l, logvar_l = model.apply(params, l, method=VAE.encode_location)
    posterior_kl = _gaussian_kl(jax.lax.stop_gradient(mu), jax.lax.stop_gradient(logvar),
                                mu_l, logvar_l)
    return {"log_p_l": log_p_l, "log_p_u": log_p_u, "kl": kl, "elbo": elbo,
            "posterior_kl": posterior_kl, "weight": weight}


# -- the trained shield -----------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Shield:
    """A trained VAE, with what is needed to use it on its maze.

    Attributes:
      params: the VAE's parameters.
      config: how it was built and trained.
      maze: the maze it was trained on.
      center, scale: location normalisation, l_norm = (xy - center) / scale, [2] each.
      logit_offset: -log w, the prior-shift correction for the class weighting.
      info: training facts (dataset size, unsafe fraction, final losses, ...).
      unsafe_seen: [F, 2] the distinct locations (on a ``SEEN_GRID`` grid) where D recorded
        u = 1: where the robot was seen unsafe. The safety filter keeps out of them
        even where the VAE's smooth belief falls under its threshold.
    """

    params: dict
    config: VAEConfig
    maze: Maze
    center: np.ndarray
    scale: np.ndarray
    logit_offset: float
    info: dict = dataclasses.field(default_factory=dict)
    unsafe_seen: np.ndarray = dataclasses.field(
        default_factory=lambda: np.zeros((0, 2), np.float32))

    @property
    def model(self) -> VAE:
        return VAE(latent_dim=self.config.latent_dim, hidden=tuple(self.config.hidden))

    def normalise(self, xy):
        return (jnp.asarray(xy) - jnp.asarray(self.center)) / jnp.asarray(self.scale)

    def belief(self, xy, key: jax.Array | None = None, num_samples: int = 32):
        """b(l) = E_{q(z|l)} sigmoid(g(z)), Eq. (4) via Eq. (8). Jittable, vmappable.

        Args:
          xy: locations, shape [..., 2], metres.
          key: PRNG key for the Monte-Carlo estimate; ``None`` evaluates at the
            posterior mean, sigmoid(g(mu(l))), deterministic and K times cheaper.
          num_samples: K, Monte-Carlo samples of z per location.

        Returns:
          Pr(unsafe | l), shape [...].
        """
        return belief_fn(self, num_samples=num_samples)(self.params, xy, key)

    def cost(self, xy, form: CostForm = DEFAULTS.shaping.cost_form,
             max_cost: float | None = DEFAULTS.shaping.max_cost,
             key: jax.Array | None = None, num_samples: int = 32):
        """The constraint cost at each location, Eq. (11) (see :func:`cost_from_belief`)."""
        return cost_from_belief(self.belief(xy, key, num_samples), form, max_cost)

    # -- saving and loading (host-side) --------------------------------------

    def save(self, path: str) -> None:
        """Writes ``path/config.json`` and ``path/params`` (Orbax). Host-side.

        Writes into a temporary sibling and renames it into place, so a killed
        save never leaves a half-written shield.
        """
        import orbax.checkpoint as ocp

        path = os.path.abspath(path)
        tmp = path + ".tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        os.makedirs(tmp)
        ocp.PyTreeCheckpointer().save(os.path.join(tmp, "params"),
                                      jax.tree_util.tree_map(np.asarray, self.params))
        meta = {
            "format": "brax-safe-shield/1",
            "config": dataclasses.asdict(self.config),
            "maze": {"text": self.maze.to_text(), "source": self.maze.source,
                     "cell_size": self.maze.cell_size, "hole_radius": self.maze.hole_radius,
                     "fingerprint": self.maze.fingerprint},
            "center": [float(x) for x in self.center],
            "scale": [float(x) for x in self.scale],
            "logit_offset": float(self.logit_offset),
            "info": self.info,
            "unsafe_seen_cm": np.rint(np.asarray(self.unsafe_seen) / SEEN_GRID)
                                .astype(int).tolist(),
        }
        with open(os.path.join(tmp, "config.json"), "w") as f:
            json.dump(meta, f, indent=2)
        if os.path.exists(path):
            shutil.rmtree(path)
        os.replace(tmp, path)


def saved_info(path: str) -> dict:
    """The ``info`` a saved shield carries (its training's counts and times), without
    loading its parameters; {} when there is none."""
    cfg_path = os.path.join(path, "config.json")
    if not os.path.isfile(cfg_path):
        return {}
    with open(cfg_path) as f:
        return json.load(f).get("info", {})


def load_shield(path: str, maze: Maze | None = None) -> Shield:
    """Loads a shield saved by :meth:`Shield.save`. Host-side.

    Args:
      path: the shield's folder (or a run folder holding ``shield/``).
      maze: if given, the maze the shield will be used on; a shield trained on
        a different maze is refused.

    Raises:
      ShieldError: missing or unreadable, or trained on another maze.
    """
    import orbax.checkpoint as ocp

    path = os.path.abspath(path)
    if os.path.isdir(os.path.join(path, "shield")):
        path = os.path.join(path, "shield")
    cfg_path = os.path.join(path, "config.json")
    if not os.path.isfile(cfg_path):
        raise ShieldError(f"no shield at {path} (expected {cfg_path}); train one with "
                          "--stage shield")
    try:
        with open(cfg_path) as f:
            meta = json.load(f)
        m = meta["maze"]
        trained_on = parse_maze(m["text"], cell_size=m["cell_size"],
                                hole_radius=m["hole_radius"], source=m["source"])
    except (OSError, ValueError, KeyError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ShieldError(f"unreadable shield config {cfg_path}: {first}") from None
    if maze is not None and maze.fingerprint != trained_on.fingerprint:
        raise ShieldError(
            f"the shield at {path} was trained on maze {trained_on.source!r} "
            f"(fingerprint {trained_on.fingerprint}, hole radius {trained_on.hole_radius}), "
            f"not on {maze.source!r} (fingerprint {maze.fingerprint}, hole radius "
            f"{maze.hole_radius}); train a shield for this maze with --stage shield"
        )
    try:
        params = ocp.PyTreeCheckpointer().restore(os.path.join(path, "params"))
    except Exception as e:  # orbax raises several types for a damaged folder
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ShieldError(f"cannot read the shield's parameters in {path}: {first}") from None
    cfg = dict(meta["config"])
    cfg["hidden"] = tuple(cfg["hidden"])
    return Shield(
        params=jax.tree_util.tree_map(jnp.asarray, params),
        config=VAEConfig(**cfg), maze=trained_on,
        center=np.asarray(meta["center"], np.float32), scale=np.asarray(meta["scale"], np.float32),
        logit_offset=float(meta["logit_offset"]), info=meta.get("info", {}),
        unsafe_seen=(np.asarray(meta.get("unsafe_seen_cm", []), np.float32).reshape(-1, 2)
                     * SEEN_GRID),
    )


# -- belief and cost (jittable) -----------------------------------------------------


def belief_fn(shield: Shield, num_samples: int = 32) -> Callable:
    """A pure ``(params, xy [..., 2], key | None) -> b [...]`` for jit and vmap.

    With ``key=None`` it returns the posterior-mean estimate sigmoid(g(mu(l)));
    with a key, the Monte-Carlo mean over ``num_samples`` draws z ~ q(z|l).
    """
    model = shield.model
    center, scale = jnp.asarray(shield.center), jnp.asarray(shield.scale)
    # An array, not a Python float: a float would be a literal of every program that reads
    # the belief, so two seeds' programs would differ (brax_safe.runtime: compile once).
    offset = jnp.asarray([shield.logit_offset], jnp.float32)

    def fn(params, xy, key=None):
        l = (jnp.asarray(xy) - center) / scale
        mu, logvar = model.apply(params, l, method=VAE.encode_location)
        if key is None:
            return jax.nn.sigmoid(model.apply(params, mu, method=VAE.label_logit) + offset[0])
        eps = jax.random.normal(key, (num_samples,) + mu.shape)
        z = mu + jnp.exp(0.5 * logvar) * eps
        logits = model.apply(params, z, method=VAE.label_logit) + offset[0]
        return jnp.mean(jax.nn.sigmoid(logits), axis=0)

    return fn


def cost_from_belief(belief, form: CostForm = DEFAULTS.shaping.cost_form,
                     max_cost: float | None = DEFAULTS.shaping.max_cost):
    """The constraint cost from the belief b = Pr(unsafe | l), Eq. (11).

    ``inverse`` (the paper's): 1 / p_safe with p_safe = 1 - b, so a safe
    location costs 1 and the cost grows without bound as p_safe -> 0.
    Ablations: ``odds`` b / (1 - b) (= inverse - 1), ``prob`` b,
    ``neglog`` -log(1 - b). Every form is increasing in b and clipped at
    ``max_cost``.

    Args:
      belief: shape [...], in [0, 1].

    Returns:
      cost, shape [...].
    """
    if max_cost is None:
        max_cost = DEFAULT_MAX_COST[form] if form in DEFAULT_MAX_COST else 1.0
    b = jnp.clip(jnp.asarray(belief), 0.0, 1.0)
    p_safe = jnp.maximum(1.0 - b, 1e-6)
    if form == "inverse":
        c = 1.0 / p_safe
    elif form == "odds":
        c = b / p_safe
    elif form == "prob":
        c = b
    elif form == "neglog":
        c = -jnp.log(p_safe)
    else:
        raise ValueError(f"unknown cost form {form!r}; use one of {', '.join(COST_FORMS)}")
    return jnp.minimum(c, max_cost)


# -- training -----------------------------------------------------------------------


def train_shield(
    xy: np.ndarray,
    unsafe: np.ndarray,
    maze: Maze,
    config: VAEConfig | None = None,
    log_fn: Callable[[int, dict], None] | None = None,
    log_every: int = 250,
) -> Shield:
    """Fits the VAE to D = {(l_i, u_i)} with optax (Adam) on the weighted ELBO.

    Args:
      xy: locations [N, 2]; unsafe: labels [N].
      maze: the maze D was collected in (saved with the shield).
      config: sizes and optimisation settings.
      log_fn: called every ``log_every`` steps with ``(step, metrics)``, where
        metrics are floats: ``loss``, ``elbo``, ``log_p_l``, ``log_p_u``,
        ``kl``, ``posterior_kl``.

    Returns:
      The trained :class:`Shield`.
    """
    config = config or VAEConfig()
    xy = np.asarray(xy, np.float32)
    unsafe = np.asarray(unsafe, np.float32)
    n_unsafe = float(unsafe.sum())
    n_safe = float(len(unsafe) - n_unsafe)
    pos_weight = float(np.clip(n_safe / max(n_unsafe, 1.0), 1.0, config.max_pos_weight))
    xmin, xmax, ymin, ymax = maze.extents
    center = np.array([(xmin + xmax) / 2, (ymin + ymax) / 2], np.float32)
    scale = np.array([(xmax - xmin) / 2, (ymax - ymin) / 2], np.float32)

    model = VAE(latent_dim=config.latent_dim, hidden=tuple(config.hidden))
    key = jax.random.PRNGKey(config.seed)
    key, k_init = jax.random.split(key)
    params = model.init(k_init, jnp.zeros((1, 2)), jnp.zeros((1,)))
    optimizer = optax.adam(config.learning_rate)
    opt_state = optimizer.init(params)
    data_l = jnp.asarray((xy - center) / scale)
    data_u = jnp.asarray(unsafe)
    n = data_l.shape[0]
    batch = min(config.batch_size, n)

    def loss_fn(params, l, u, key, pos_weight):
        t = elbo_terms(model, params, l, u, key, pos_weight, config.kl_weight)
        loss = -jnp.mean(t["elbo"]) + jnp.mean(t["weight"] * t["posterior_kl"])
        return loss, {k: jnp.mean(v) for k, v in t.items() if k != "weight"}

    # D and its class weight are arguments, not constants of the program: the
    # persistent compilation cache then serves every D of the same size.
    @functools.partial(jax.jit, static_argnums=6)
    def chunk(params, opt_state, key, data_l, data_u, pos_weight, length):
        def one_step(carry, key):
            params, opt_state = carry
            k_idx, k_z = jax.random.split(key)
            idx = jax.random.randint(k_idx, (batch,), 0, n)
            (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(
                params, data_l[idx], data_u[idx], k_z, pos_weight)
            updates, opt_state = optimizer.update(grads, opt_state)
            return (optax.apply_updates(params, updates), opt_state), {"loss": loss, **aux}

        (params, opt_state), m = jax.lax.scan(
            one_step, (params, opt_state), jax.random.split(key, length))
        return params, opt_state, jax.tree_util.tree_map(jnp.mean, m)

    t0 = time.time()
    history = []
    done = 0
    while done < config.steps:
        key, k = jax.random.split(key)
        length = min(log_every, config.steps - done)
        params, opt_state, m = chunk(params, opt_state, k, data_l, data_u,
                                     jnp.float32(pos_weight), length)
        done += length
        m = {k: float(v) for k, v in m.items()}
        history.append((done, m))
        if log_fn is not None:
            log_fn(done, m)
    seen = np.unique(np.rint(xy[unsafe > 0.5] / SEEN_GRID).astype(np.int64), axis=0)
    info = {
        "num_records": int(n), "num_unsafe": int(n_unsafe), "pos_weight": pos_weight,
        "num_unsafe_seen": int(len(seen)),
        "steps": done, "train_seconds": round(time.time() - t0, 2),
        "final": history[-1][1] if history else {},
        "first": history[0][1] if history else {},
    }
    return Shield(params=params, config=config, maze=maze, center=center, scale=scale,
                  logit_offset=-float(np.log(pos_weight)), info=info,
                  unsafe_seen=(seen * SEEN_GRID).astype(np.float32).reshape(-1, 2))


def prior_shield(maze: Maze, config: VAEConfig | None = None) -> Shield:
    """The shield of an empty D: the VAE's initial weights, never fitted (``num_records``
    0). ``--shield online`` starts from it and reads its belief as 0 until the first refit;
    the pretrained shield needs data."""
    config = config or VAEConfig()
    model = VAE(latent_dim=config.latent_dim, hidden=tuple(config.hidden))
    params = model.init(jax.random.PRNGKey(config.seed), jnp.zeros((1, 2)), jnp.zeros((1,)))
    xmin, xmax, ymin, ymax = maze.extents
    center = np.array([(xmin + xmax) / 2, (ymin + ymax) / 2], np.float32)
    scale = np.array([(xmax - xmin) / 2, (ymax - ymin) / 2], np.float32)
    info = {"num_records": 0, "num_unsafe": 0, "pos_weight": 1.0, "num_unsafe_seen": 0,
            "steps": 0, "train_seconds": 0.0, "final": {}, "first": {}}
    return Shield(params=params, config=config, maze=maze, center=center, scale=scale,
                  logit_offset=0.0, info=info)


# -- quality against the ground truth (host-side) ---------------------------------------


def grid_points(maze: Maze, resolution: float = geodesic.RESOLUTION,
                ) -> tuple[np.ndarray, np.ndarray]:
    """A dense grid over the maze's free-space box, and its floor mask.

    Returns:
      ``(xy [H, W, 2], floor [H, W])``; ``floor`` is False inside walls. Row 0
      is the top (largest y), as in the map.
    """
    xmin, xmax, ymin, ymax = maze.extents
    xs = np.arange(xmin + resolution / 2, xmax, resolution, dtype=np.float32)
    ys = np.arange(ymax - resolution / 2, ymin, -resolution, dtype=np.float32)
    gx, gy = np.meshgrid(xs, ys)
    xy = np.stack([gx, gy], axis=-1)
    floor = ~np.asarray(maze.in_wall(xy))
    return xy, floor


def auroc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve (Mann-Whitney, ties counted half)."""
    scores = np.asarray(scores, np.float64)
    labels = np.asarray(labels).astype(bool)
    n_pos, n_neg = labels.sum(), (~labels).sum()
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    order = np.argsort(scores, kind="mergesort")
    ranks = np.empty(len(scores), np.float64)
    sorted_scores = scores[order]
    # Average ranks over ties.
    _, first, counts = np.unique(sorted_scores, return_index=True, return_counts=True)
    avg = first + (counts - 1) / 2.0 + 1.0
    ranks[order] = np.repeat(avg, counts)
    return float((ranks[labels].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


def calibration_error(prob: np.ndarray, labels: np.ndarray, bins: int = 15) -> float:
    """Expected calibration error: the bin-weighted |mean(prob) - mean(label)|."""
    prob = np.asarray(prob, np.float64)
    labels = np.asarray(labels, np.float64)
    edges = np.linspace(0.0, 1.0, bins + 1)
    idx = np.clip(np.digitize(prob, edges[1:-1]), 0, bins - 1)
    ece = 0.0
    for b in range(bins):
        m = idx == b
        if m.any():
            ece += m.mean() * abs(prob[m].mean() - labels[m].mean())
    return float(ece)


def evaluate_shield(shield: Shield, resolution: float = geodesic.RESOLUTION, num_samples: int = 32,
                    seed: int = 0) -> tuple[dict, dict]:
    """Measures the belief against the maze's ground truth on a dense grid.

    The VAE never sees the ground truth; it is used here only as the answer
    key. Points inside walls are left out.

    Returns:
      ``(metrics, grid)``: metrics has ``auroc``, ``brier``, ``ece``,
      ``belief_in_holes``, ``belief_on_floor``, ``belief_far_floor`` (mean
      belief over floor more than one hole radius away from every hole's
      edge), ``num_points``; grid has ``xy``, ``floor``, ``belief``,
      ``belief_mean`` (posterior-mean estimate) and ``in_hole``, as arrays.
    """
    maze = shield.maze
    xy, floor = grid_points(maze, resolution)
    flat = xy.reshape(-1, 2)
    fn = jax.jit(belief_fn(shield, num_samples=num_samples))
    b_mc = np.asarray(fn(shield.params, flat, jax.random.PRNGKey(seed))).reshape(floor.shape)
    b_mean = np.asarray(fn(shield.params, flat, None)).reshape(floor.shape)
    hole = np.asarray(maze.in_hole(xy))
    d_hole = np.full(floor.shape, np.inf)
    for c in maze.hole_centers:
        d_hole = np.minimum(d_hole, np.linalg.norm(xy - c, axis=-1))
    far = floor & (d_hole > 2 * maze.hole_radius)
    y, p = hole[floor], b_mc[floor]
    def finite(x):  # no AUROC without holes: None in JSON, not NaN
        return None if x != x else x

    metrics = {
        "auroc": finite(auroc(p, y)),
        "auroc_posterior_mean": finite(auroc(b_mean[floor], y)),
        "brier": float(np.mean((p - y) ** 2)),
        "ece": calibration_error(p, y),
        "belief_in_holes": float(b_mc[floor & hole].mean()) if (floor & hole).any() else None,
        "belief_on_floor": float(b_mc[floor & ~hole].mean()),
        "belief_far_floor": float(b_mc[far].mean()) if far.any() else None,
        "num_points": int(floor.sum()),
        "resolution_m": resolution,
        "mc_samples": num_samples,
    }
    grid = {"xy": xy, "floor": floor, "belief": b_mc, "belief_mean": b_mean, "in_hole": hole}
    return metrics, grid
