"""World model on the (masked) latent space: dynamics ``p(s'|s,a)`` and reward ``p(r|s,a)``.

Both are diagonal Gaussians given by :class:`mqvae_jax.core.networks.GaussianMLP` (Table A2:
``Dense -> LayerNorm -> Tanh`` hidden layers, linear mean / log-std heads). The state ``s`` is
the encoder mean ``E_{p(z|x)}[z]`` of the VAE, restricted to the kept latent dimensions
(``mask``) or all ``|Z|`` of them. This module owns the config, a fresh model
(:func:`init_world_model`), its likelihood (:func:`nll`, :func:`divergence_bound`), decoding
predicted states, its size (Table 2) and its file (save / load, one model or an ensemble);
the model itself, :class:`WorldModel` (its mask included), and :class:`WorldEnsemble` are the
pytrees of :mod:`mqvae_jax.world.pytrees` (re-exported here); the NLL training and the tuples
it learns from are :mod:`mqvae_jax.world.training`.

Reading of the paper where it is silent (recorded here so results can be judged):

* The dynamics head predicts ``s'`` itself (``predict_delta=False``, the paper's
  ``p(s'|s,a)``); ``predict_delta=True`` predicts ``s' - s`` instead.
* ``log_std`` of both heads is softly bounded to ``[min_log_std, max_log_std]`` so the NLL of
  nearly constant (collapsed) latent dimensions stays finite.

For planning, :func:`model_fn` returns a pytree-callable (the weights are leaves, not
constants), so jit-compiled planners do not recompile when the weights change.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from pathlib import Path
import jax
import jax.numpy as jnp
import numpy as np

from mqvae_jax.core.data import atomic_write
from mqvae_jax.core.distributions import continuous_bernoulli_mean, gaussian_log_prob
from mqvae_jax.core.latent import mask_indices
from mqvae_jax.core.networks import GaussianMLP, count_params
from mqvae_jax.world.pytrees import WorldEnsemble, WorldModel

FORMAT_VERSION = 1
#: ``format_version`` of a file holding an ensemble (:func:`save_world_model`).
ENSEMBLE_FORMAT_VERSION = 2


class WorldModelError(ValueError):
    """A world-model file is missing, corrupt, or does not match the expected model."""


# --------------------------------------------------------------------------- config


@dataclasses.dataclass(frozen=True)
class WorldModelConfig:
    """Hyper-parameters of the world model (Tables A2 and learn)."""

    dyn_hidden: tuple[int, ...] = (50, 50)
    rew_hidden: tuple[int, ...] = (20, 10)
    dyn_lr: float = 1e-3
    rew_lr: float = 3e-4
    batch_size: int = 512
    epochs: int = 100
    seed: int = 0
    predict_delta: bool = False
    min_log_std: float = -7.0
    max_log_std: float = 2.0
    # Fit on states standardised with the training split's per-dim mean / std (the inputs of
    # both nets only; the targets stay in latent units), then fold the affine map into the first
    # layers (:func:`fold_input_standardization`): the saved model takes raw latents.
    standardize_input: bool = False
    # beta-NLL (Seitzer et al. 2022, "On the pitfalls of heteroscedastic uncertainty estimation"):
    # every dimension's NLL weighted by stop_gradient(sigma^(2 beta)) during training, so the
    # fit cannot buy a loose mean in rarely seen states with a large variance there. 0 is the
    # plain NLL (the paper); 1 gives the means the gradient of the squared error. Validation,
    # model selection and the reported NLL stay the plain NLL.
    nll_beta: float = 0.0

    def __post_init__(self):
        object.__setattr__(self, "dyn_hidden", tuple(int(u) for u in self.dyn_hidden))
        object.__setattr__(self, "rew_hidden", tuple(int(u) for u in self.rew_hidden))
        self.validate()

    def validate(self) -> "WorldModelConfig":
        for name in ("dyn_hidden", "rew_hidden"):
            h = getattr(self, name)
            if len(h) < 1 or any(u < 1 for u in h):
                raise ValueError(f"{name}: need at least one hidden layer of >= 1 unit, got {h}")
        for name in ("dyn_lr", "rew_lr"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be > 0, got {getattr(self, name)}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size: must be >= 1, got {self.batch_size}")
        if self.epochs < 1:
            raise ValueError(f"epochs: must be >= 1, got {self.epochs}")
        if self.standardize_input and self.predict_delta:
            raise ValueError("standardize_input: needs predict_delta=False (a delta head would add the "
                             "standardised state to a prediction in latent units)")
        if not 0.0 <= self.nll_beta <= 1.0:
            raise ValueError(f"nll_beta: must be in [0, 1] (0: the NLL), got {self.nll_beta}")
        if not self.min_log_std < self.max_log_std:
            raise ValueError(f"min_log_std < max_log_std required, got {self.min_log_std}, {self.max_log_std}")
        return self

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# --------------------------------------------------------------------------- model


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3))
def _init_params(state_dim, action_dim, dyn_hidden, rew_hidden, key):
    # One jit for both inits: eager flax init compiles every op separately (slow on 2 cores).
    k_dyn, k_rew = jax.random.split(key)
    x = jnp.zeros((1, state_dim + action_dim), jnp.float32)
    return (GaussianMLP(hidden=dyn_hidden, out_dim=state_dim).init(k_dyn, x),
            GaussianMLP(hidden=rew_hidden, out_dim=1).init(k_rew, x))


def init_world_model(state_dim: int, action_dim: int, cfg: WorldModelConfig, key, mask=None,
                     latent_dim: int | None = None) -> WorldModel:
    """Fresh (untrained) world model for ``S = state_dim``, ``A = action_dim``."""
    if state_dim < 1 or action_dim < 1:
        raise ValueError(f"state_dim/action_dim: must be >= 1, got {state_dim}, {action_dim}")
    mask_t = None if mask is None else tuple(bool(m) for m in np.asarray(mask).reshape(-1))
    if mask_t is not None and sum(mask_t) != state_dim:
        raise ValueError(f"mask: keeps {sum(mask_t)} dims but state_dim is {state_dim}")
    if latent_dim is None:
        latent_dim = len(mask_t) if mask_t is not None else state_dim
    dyn, rew = _init_params(state_dim, action_dim, cfg.dyn_hidden, cfg.rew_hidden, key)
    return WorldModel(dyn_params=dyn, rew_params=rew, state_dim=int(state_dim), action_dim=int(action_dim),
                      latent_dim=int(latent_dim), dyn_hidden=cfg.dyn_hidden, rew_hidden=cfg.rew_hidden,
                      mask=mask_t, predict_delta=cfg.predict_delta, min_log_std=cfg.min_log_std,
                      max_log_std=cfg.max_log_std)


# --------------------------------------------------------------------------- likelihood


def nll_terms(wm: WorldModel, s, a, s_next, r):
    """Per-sample negative log-likelihoods ``(dyn [N], rew [N])`` of the arrays (traceable)."""
    mean, log_std = wm.dynamics(s, a)
    dyn = -gaussian_log_prob(s_next, mean, log_std, event_ndim=1)
    rm, rls = wm.reward(s, a)
    rew = -gaussian_log_prob(r, rm, rls, event_ndim=0)
    return dyn, rew


def beta_nll(x, mean, log_std, beta: float):
    """Elementwise beta-NLL (Seitzer et al. 2022): the Gaussian NLL of ``x`` weighted by
    ``stop_gradient(sigma^(2 beta))``. The weight moves no gradient itself, so at ``beta = 1``
    the gradient reaching ``mean`` is that of ``0.5 (x - mean)^2``; ``beta = 0`` is the NLL."""
    return jax.lax.stop_gradient(jnp.exp(2.0 * beta * log_std)) * -gaussian_log_prob(x, mean, log_std, event_ndim=0)


def beta_nll_terms(wm: WorldModel, s, a, s_next, r, beta: float):
    """The training loss of ``WorldModelConfig.nll_beta``: per-sample ``(dyn [N], rew [N])`` of
    :func:`beta_nll`, summed over the state dims as :func:`nll_terms` sums its NLL (which it
    equals at ``beta = 0``)."""
    mean, log_std = wm.dynamics(s, a)
    rm, rls = wm.reward(s, a)
    return jnp.sum(beta_nll(s_next, mean, log_std, beta), axis=-1), beta_nll(r, rm, rls, beta)


@jax.jit
def nll(wm: WorldModel, data) -> dict:
    """Per-sample negative log-likelihoods ``dict(dyn [N], rew [N])`` (nats; ``dyn`` summed
    over the ``S`` state dimensions). The test NLL of Fig. 11."""
    dyn, rew = nll_terms(wm, data["s"], data["a"], data["s_next"], data["r"])
    return {"dyn": dyn, "rew": rew}


def divergence_bound(wm: WorldModel) -> dict:
    """Largest mean test NLL (nats per sample) a world model that did not diverge can have:
    per predicted dimension, the NLL of a one-unit error at the tightest allowed std
    (``0.5 exp(-2 min_log_std)``, 6.0e5 nats at ``min_log_std = -7``). The encoder means are
    ~N(0, 1), so a model above it predicts, on average, worse than one unit off with maximal
    confidence: it has diverged (a learning rate of 1e12 gives ~1e29 on the data of
    tests/test_run_folders.py), it has not merely learnt
    little. ``{"dyn": state_dim * b, "rew": b}``."""
    b = 0.5 * math.exp(-2.0 * wm.min_log_std)
    return {"dyn": wm.state_dim * b, "rew": b}


# --------------------------------------------------------------------------- prediction


def input_standardization(s) -> tuple[np.ndarray, np.ndarray]:
    """Per-dimension ``(mean, std)`` of the states ``s [N, S]`` (std floored at 1e-6, so a
    constant dimension maps to 0 instead of dividing by 0)."""
    s = np.asarray(s, np.float64)
    return s.mean(0).astype(np.float32), np.maximum(s.std(0), 1e-6).astype(np.float32)


def fold_input_standardization(wm: WorldModel, mean, std) -> WorldModel:
    """The model ``wm`` trained on ``(s - mean) / std``, rewritten to take ``s`` itself.

    Only the first Dense layer of each net sees ``s``: ``((s - m) / d) W_s + a W_a + b =
    s (W_s / d) + a W_a + (b - (m / d) W_s)``, exact up to float rounding, so the rollouts, the
    Pallas kernels and the saved file need nothing new. Works on one model or an ensemble's
    stacked parameters (leading member axis)."""
    mean, std = jnp.asarray(mean, jnp.float32), jnp.asarray(std, jnp.float32)
    S = wm.state_dim

    def fold(params):
        first = params["params"]["_DenseBlock_0"]["Dense_0"]
        w, b = first["kernel"], first["bias"]  # [..., S + A, H], [..., H]
        ws = w[..., :S, :] / std[:, None]
        b2 = b - jnp.einsum("s,...sh->...h", mean, ws)
        new_first = {"kernel": jnp.concatenate([ws, w[..., S:, :]], axis=-2), "bias": b2}
        block = {**params["params"]["_DenseBlock_0"], "Dense_0": new_first}
        return {**params, "params": {**params["params"], "_DenseBlock_0": block}}

    return wm.replace(dyn_params=fold(wm.dyn_params), rew_params=fold(wm.rew_params))


def unmask_latent(s, mask, fill=None):
    """Map masked states ``[..., S]`` back to full latents ``[..., |Z|]`` for the VAE decoder.

    Dropped dimensions get ``fill`` (``[|Z|]``, e.g. the dataset mean of ``z``) or zeros. With
    ``mask=None`` ``s`` is returned unchanged.
    """
    s = jnp.asarray(s)
    if mask is None:
        return s
    m = np.asarray(mask, bool).reshape(-1)
    if s.shape[-1] != int(m.sum()):
        raise ValueError(f"unmask_latent: s has {s.shape[-1]} dims but mask keeps {int(m.sum())}")
    base = jnp.zeros(s.shape[:-1] + (m.shape[0],), s.dtype) if fill is None else \
        jnp.broadcast_to(jnp.asarray(fill, s.dtype), s.shape[:-1] + (m.shape[0],))
    return base.at[..., mask_indices(m)].set(s)


def decode_states(vae_model, vae_params, wm: WorldModel, states, fill=None) -> dict:
    """Decode predicted states ``[T, S]`` to observations: ``img`` ``[T,64,64,3]`` in [0, 1]
    (continuous-Bernoulli mean) and ``vec`` ``[T, Dv]`` (Gaussian mean)."""
    z = unmask_latent(states, wm.mask, fill)
    out = vae_model.apply(vae_params, z, method=vae_model.decode)
    return {"img": continuous_bernoulli_mean(out["img_logits"]), "vec": out["vec_mean"]}


# --------------------------------------------------------------------------- size (Table 2)


def layer_sizes(wm: WorldModel) -> dict:
    """Per-layer ``(in, out)`` of each network (heads: mean and log-std counted as one layer
    with ``2 * out`` outputs) and the sum of inputs and outputs over all layers."""
    out = {}
    for name, hidden, o in (("dynamics", wm.dyn_hidden, wm.state_dim), ("reward", wm.rew_hidden, 1)):
        sizes = [wm.state_dim + wm.action_dim, *hidden]
        layers = [(sizes[i], sizes[i + 1]) for i in range(len(hidden))] + [(sizes[-1], 2 * o)]
        out[name] = {"layers": layers, "io": int(sum(i + j for i, j in layers))}
    out["total_io"] = out["dynamics"]["io"] + out["reward"]["io"]
    return out


def param_count(wm: WorldModel) -> dict:
    """``dict(dynamics, reward, total)`` numbers of trainable parameters (Table 2)."""
    d, r = count_params(wm.dyn_params), count_params(wm.rew_params)
    return {"dynamics": d, "reward": r, "total": d + r}


# --------------------------------------------------------------------------- save / load


def _paths(tree, prefix) -> dict:
    return {prefix + "/" + "/".join(str(p.key) for p in path): leaf
            for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]}


def _flatten(tree, prefix) -> dict:
    return {k: np.asarray(v) for k, v in _paths(tree, prefix).items()}


def save_world_model(path, wm) -> None:
    """Write ``wm`` to one ``.npz`` (weights + JSON metadata), atomically.

    ``wm`` may also be a :class:`~mqvae_jax.world.ensemble.WorldEnsemble`: its ``E`` members go
    into the same one file, every parameter with a leading ``[E]`` member axis and
    ``ensemble_size`` in the metadata (``format_version`` :data:`ENSEMBLE_FORMAT_VERSION`, so a
    reader that knows only single models refuses it by its version). A single model's file is
    unchanged (:data:`FORMAT_VERSION`)."""
    path = Path(path)
    size = wm.size if isinstance(wm, WorldEnsemble) else None
    one = wm.stacked if size is not None else wm
    meta = {"format_version": FORMAT_VERSION, "state_dim": one.state_dim, "action_dim": one.action_dim,
            "latent_dim": one.latent_dim, "dyn_hidden": list(one.dyn_hidden), "rew_hidden": list(one.rew_hidden),
            "mask": None if one.mask is None else [bool(m) for m in one.mask], "predict_delta": one.predict_delta,
            "min_log_std": one.min_log_std, "max_log_std": one.max_log_std}
    if size is not None:
        meta.update(format_version=ENSEMBLE_FORMAT_VERSION, ensemble_size=int(size))
    arrays = {**_flatten(one.dyn_params, "dyn"), **_flatten(one.rew_params, "rew"),
              "__meta__": np.frombuffer(json.dumps(meta).encode(), np.uint8)}
    def write(tmp):
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)

    atomic_write(path, write)


def load_world_model(path, expect_state_dim: int | None = None, expect_action_dim: int | None = None):
    """Read a file of :func:`save_world_model`: a :class:`WorldModel`, or a
    :class:`~mqvae_jax.world.ensemble.WorldEnsemble` when the file holds an ensemble (files from
    before ensembles hold one model and load as before). Raises :class:`WorldModelError` when it is
    missing, corrupt, or its shapes do not match (including the optional expectations)."""
    path = Path(path)
    if not path.exists():
        raise WorldModelError(f"{path}: no such world-model file")
    try:
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
        meta = json.loads(bytes(arrays.pop("__meta__")).decode())
    except Exception as e:  # zipfile / json / key errors all mean the same thing here
        raise WorldModelError(f"{path}: corrupt world-model file ({type(e).__name__}: {e})") from e
    size = meta.get("ensemble_size")
    version = FORMAT_VERSION if size is None else ENSEMBLE_FORMAT_VERSION
    if meta.get("format_version") != version:
        raise WorldModelError(f"{path}: format_version {meta.get('format_version')} != {version}")
    if size is not None and not (isinstance(size, int) and size >= 1):
        raise WorldModelError(f"{path}: ensemble_size must be an integer >= 1, got {size!r}")
    lead = () if size is None else (size,)
    cfg = WorldModelConfig(dyn_hidden=tuple(meta["dyn_hidden"]), rew_hidden=tuple(meta["rew_hidden"]),
                           predict_delta=meta["predict_delta"], min_log_std=meta["min_log_std"],
                           max_log_std=meta["max_log_std"])
    tmpl = jax.eval_shape(lambda: init_world_model(meta["state_dim"], meta["action_dim"], cfg, jax.random.PRNGKey(0),
                                                   mask=meta["mask"], latent_dim=meta["latent_dim"]))
    want = {k: v for pre, tree in (("dyn", tmpl.dyn_params), ("rew", tmpl.rew_params))
            for k, v in _paths(tree, pre).items()}
    if set(want) != set(arrays):
        raise WorldModelError(f"{path}: parameter names differ from the model in its metadata "
                              f"(missing {sorted(set(want) - set(arrays))[:3]}, extra {sorted(set(arrays) - set(want))[:3]})")
    for k, v in want.items():
        if arrays[k].shape != lead + v.shape:
            raise WorldModelError(f"{path}: '{k}' has shape {arrays[k].shape}, expected {lead + v.shape}")
        if not np.all(np.isfinite(arrays[k])):
            raise WorldModelError(f"{path}: '{k}' contains NaN or inf")
    if expect_state_dim is not None and meta["state_dim"] != expect_state_dim:
        raise WorldModelError(f"{path}: state_dim {meta['state_dim']} != expected {expect_state_dim}")
    if expect_action_dim is not None and meta["action_dim"] != expect_action_dim:
        raise WorldModelError(f"{path}: action_dim {meta['action_dim']} != expected {expect_action_dim}")

    def fill(tree, prefix):
        paths, treedef = jax.tree_util.tree_flatten_with_path(tree)
        leaves = [jnp.asarray(arrays[prefix + "/" + "/".join(str(p.key) for p in pth)]) for pth, _ in paths]
        return jax.tree_util.tree_unflatten(treedef, leaves)

    wm = tmpl.replace(dyn_params=fill(tmpl.dyn_params, "dyn"), rew_params=fill(tmpl.rew_params, "rew"))
    if size is None:
        return wm
    return WorldEnsemble(stacked=wm)

