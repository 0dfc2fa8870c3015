"""The paper's baselines (Section IV) as learners with the interface of
:class:`kdpp_jax.learner.Learner`: ``init(**hyper)``, ``iteration(state, key) -> (state, metrics)``
with KDPP's metric keys, plus ``feature_count`` and ``seed_batching``.

* :mod:`.features`: tensor-product RBF grid features, used only through their factorised inner
  products;
* :mod:`.dpp_linear`: DPP with linear function approximation on the grid (Eqs. 8-10), in the dual;
* :mod:`.lspi`: LSPI on the grid (dual LSTD-Q) and KLSPI on an ALD dictionary (primal, whitened).

Constructing DPP or LSPI raises :class:`Intractable` when the N x N dual system would need more than
``algo.max_dual_gb``.
"""

from __future__ import annotations

from kdpp_jax.baselines.dpp_linear import DppLinearLearner, DualState
from kdpp_jax.baselines.features import Intractable, grid_feature_count
from kdpp_jax.baselines.lspi import KlspiLearner, KlspiState, LspiLearner

#: ``algo.name`` -> learner class
BASELINES = {"dpp": DppLinearLearner, "lspi": LspiLearner, "klspi": KlspiLearner}


def make_baseline(name: str, env, config, algo, precision=None, dtype=None):
    """The baseline learner ``name`` ("dpp", "lspi" or "klspi") on ``env``."""
    import jax.numpy as jnp

    from kdpp_jax.kernels import HIGHEST

    if name not in BASELINES:
        raise ValueError(f"unknown baseline {name!r}; expected one of {sorted(BASELINES)}")
    return BASELINES[name](env, config, algo, HIGHEST if precision is None else precision,
                           jnp.float32 if dtype is None else dtype)


__all__ = [
    "BASELINES",
    "DppLinearLearner",
    "DualState",
    "Intractable",
    "KlspiLearner",
    "KlspiState",
    "LspiLearner",
    "grid_feature_count",
    "make_baseline",
]
