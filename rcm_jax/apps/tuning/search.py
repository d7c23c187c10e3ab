"""The random-search baseline that `rcm-jax tune` compares the gradient tuning with."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from rcm_jax.apps import cluster
from rcm_jax.apps.tuning.config import TuneConfig
from rcm_jax.apps.tuning.loss import SEARCH_BOX, init, logit
from rcm_jax.apps.tuning.optimize import compiled_loss


def random_search(cfg: TuneConfig, n_candidates: int, train, loss=None, seed: int = 0):
    """Best of n log-uniform candidates in SEARCH_BOX by training loss (one rollout batch each)."""
    _, evaluate, _ = compiled_loss(cfg, train)
    rng = np.random.default_rng(seed + 12345)
    template = init(jax.tree_util.tree_map(lambda x: x[0], train), cfg.params)
    best, best_v = None, float("inf")
    for _ in range(n_candidates):
        theta = {}
        for n, v in template.items():
            lo, hi = SEARCH_BOX[n]
            x = np.exp(rng.uniform(np.log(lo), np.log(hi), np.shape(v)))
            theta[n] = jnp.asarray(logit(x) if n == "K_0" else np.log(x), v.dtype)
        value, _ = evaluate(cluster.replicated(theta), train)  # train may be sharded
        if float(value) < best_v:
            best, best_v = theta, float(value)
    return best, best_v
