"""Gaussian product kernel on state-action points x = [s, a].

Conventions: states are ``(..., ds)`` arrays, action codes ``(..., da)`` arrays (the environment's
``action_codes`` rows). The kernel on the concatenated point is

    k([s, a], [s', a']) = exp(-|s - s'|^2 / (2 l_s^2)) * exp(-|a - a'|^2 / (2 l_a^2))
                        = k_s(s, s') * k_a(a, a'),

with separate state and action length scales and unit amplitude, so k(x, x) = 1. The product form is
what makes the all-action preferences cheap (:mod:`kdpp_jax.preferences`).

Squared distances go through the matmul identity |x|^2 + |y|^2 - 2 x.y with an explicit matmul
precision: on GPUs the default float32 matmul runs in TF32 (about 1e-3 relative error), which is far
above the ALD threshold of 1e-4, so Gram matrices default to ``Precision.HIGHEST``.

Every kernel and preference function takes that ``precision`` argument and passes it to its
matmuls. Besides XLA's three precision levels it may be one of XLA's float32 *dot algorithms*
(:data:`MATMUL_PRECISIONS`, chosen by name with :func:`matmul_precision`): ``"bf16x6"`` splits each
float32 operand into three bfloat16 parts and sums six of their nine products on the tensor cores
(the three dropped are below float32's rounding), ``"bf16x3"`` splits into two parts and keeps
three products (about 16 significant bits), ``"tf32x3"`` splits into two TF32 parts and keeps
three products (about 22 bits). On a GPU these run on the tensor cores,
where true float32 (``HIGHEST``) does not; they are float32 algorithms, so float64 runs keep
``HIGHEST``.
"""

from __future__ import annotations

import functools
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp

HIGHEST = jax.lax.Precision.HIGHEST

_ALGORITHMS = jax.lax.DotAlgorithmPreset
#: the matmul precisions a run may name (``run.precision``)
MATMUL_PRECISIONS = {
    "highest": jax.lax.Precision.HIGHEST,
    "high": jax.lax.Precision.HIGH,
    "default": jax.lax.Precision.DEFAULT,
    "bf16x6": _ALGORITHMS.BF16_BF16_F32_X6,
    "bf16x3": _ALGORITHMS.BF16_BF16_F32_X3,
    "tf32x3": _ALGORITHMS.TF32_TF32_F32_X3,
}
#: the names in :data:`MATMUL_PRECISIONS` that are float32 dot algorithms
FLOAT32_ALGORITHMS = tuple(n for n, p in MATMUL_PRECISIONS.items() if isinstance(p, _ALGORITHMS))


def matmul_precision(name: str, dtype=jnp.float32, backend: str | None = None):
    """The ``precision`` argument that ``name`` (a key of :data:`MATMUL_PRECISIONS`) stands for,
    for matmuls in ``dtype`` on ``backend`` (default: JAX's default backend).

    The float32 dot algorithms exist for a GPU's tensor cores. Elsewhere they resolve to
    ``HIGHEST`` with a warning: a CPU's float32 matmul is true float32 already, and XLA's CPU
    backend implements the algorithms for some dots and not others (a vector-vector product
    fails to compile). Raises ``ValueError`` for an unknown name and for a float32 algorithm
    asked for in another dtype."""
    if name not in MATMUL_PRECISIONS:
        raise ValueError(f"unknown matmul precision {name!r}; one of "
                         f"{', '.join(map(repr, MATMUL_PRECISIONS))}")
    if name in FLOAT32_ALGORITHMS:
        if jnp.dtype(dtype) != jnp.float32:
            raise ValueError(f"matmul precision {name!r} is a float32 algorithm; "
                             f"{jnp.dtype(dtype).name} matmuls use 'highest'")
        backend = backend or jax.default_backend()
        if backend != "gpu":
            warnings.warn(f"matmul precision {name!r} is a GPU tensor-core algorithm; on the "
                          f"{backend} matmuls run at 'highest' (true float32)", RuntimeWarning,
                          stacklevel=2)
            return HIGHEST
    return MATMUL_PRECISIONS[name]


def precision_runs_here(precision, dtype=jnp.float32) -> str | None:
    """``None`` if matmuls with ``precision`` in ``dtype`` compile and run on the default backend
    in the shapes the learner uses (matrix-matrix, matrix-vector, vector-matrix, vector-vector,
    batched), else XLA's reason."""
    m, v = jnp.ones((16, 16), dtype), jnp.ones((16,), dtype)

    def dots(m, v):
        mm = functools.partial(jnp.matmul, precision=precision)
        return mm(m, m), mm(m, v), mm(v, m), mm(v, v), jax.vmap(mm)(m[None], m[None])

    try:
        jax.block_until_ready(jax.jit(dots)(m, v))
    except Exception as e:  # noqa: BLE001 - any failure to lower or run means: not here
        return f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
    return None


class KernelParams(NamedTuple):
    """Length scales of the product kernel (a pytree, so it can be vmapped or differentiated)."""

    state_length_scale: jax.Array | float
    action_length_scale: jax.Array | float


def squared_distances(x: jax.Array, y: jax.Array, precision=HIGHEST) -> jax.Array:
    """Pairwise squared Euclidean distances, ``(n, d), (m, d) -> (n, m)``, clipped at 0."""
    if x.ndim != 2 or y.ndim != 2 or x.shape[1] != y.shape[1]:
        raise ValueError(f"expected (n, d) and (m, d) arrays, got {x.shape} and {y.shape}")
    cross = jnp.matmul(x, y.T, precision=precision)
    sq = jnp.sum(x * x, axis=1)[:, None] + jnp.sum(y * y, axis=1)[None, :] - 2.0 * cross
    return jnp.maximum(sq, 0.0)


def rbf_gram(x: jax.Array, y: jax.Array, length_scale, precision=HIGHEST) -> jax.Array:
    """Gaussian (RBF) cross-Gram matrix ``exp(-|x_i - y_j|^2 / (2 l^2))``, ``(n, m)``."""
    return jnp.exp(-0.5 * squared_distances(x, y, precision) / jnp.square(length_scale))


def state_gram(s: jax.Array, s_dict: jax.Array, params: KernelParams, precision=HIGHEST):
    """State factor k_s of the product kernel, ``(n, ds), (m, ds) -> (n, m)``."""
    return rbf_gram(s, s_dict, params.state_length_scale, precision)


def action_gram(a: jax.Array, a_dict: jax.Array, params: KernelParams, precision=HIGHEST):
    """Action factor k_a of the product kernel, ``(n, da), (m, da) -> (n, m)``."""
    return rbf_gram(a, a_dict, params.action_length_scale, precision)


def product_gram(s, a, s_dict, a_dict, params: KernelParams, precision=HIGHEST) -> jax.Array:
    """Cross-Gram matrix of state-action points, ``K[i, j] = k([s_i, a_i], [s'_j, a'_j])``."""
    return state_gram(s, s_dict, params, precision) * action_gram(a, a_dict, params, precision)


def product_kernel(s, a, s2, a2, params: KernelParams) -> jax.Array:
    """The kernel on one pair of points (reference form, no matmul identity)."""
    ds = jnp.sum(jnp.square(s - s2)) / jnp.square(params.state_length_scale)
    da = jnp.sum(jnp.square(a - a2)) / jnp.square(params.action_length_scale)
    return jnp.exp(-0.5 * (ds + da))
