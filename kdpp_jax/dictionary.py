"""The sparse kernel dictionary D_k (Section III-B, Algorithm 1 lines 7-15) as a padded buffer.

The dictionary is a fixed-capacity buffer so that every shape stays static under ``jit``:

* ``states (C, ds)``, ``actions (C, da)``: the stored points x~_m = [s~_m, a~_m]; rows at and past
  ``count`` are padding and never read unmasked.
* ``chol (C, C)``: the lower Cholesky factor of ``K_MM + jitter * I`` over the first ``count``
  points, with an identity block on the padding. Appending a point appends one row, so the factor
  is maintained exactly and incrementally (never an inverse).
* ``count``: int32 number of points in use; ``mask = arange(C) < count``.

Padding never changes a result: padded kernel columns are masked to zero and the identity block of
``chol`` keeps them decoupled, so two capacities give the same answer (tested).

The approximate-linear-dependence (ALD) novelty of Eq. 19 is the posterior variance

    delta(x) = k(x, x) - k_M(x)^T (K_MM + jitter I)^-1 k_M(x) = 1 - |L^-1 k_M(x)|^2,

and a sample joins the dictionary when ``delta > TOL`` (Eq. 19, line 13). Samples are processed in
order (line 7); :func:`grow_dictionary` gives exactly the result of that sequential loop, but a
rejected sample costs O(B) rather than a triangular solve against the whole buffer.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.scipy.linalg import solve_triangular

from kdpp_jax.kernels import HIGHEST, KernelParams, product_gram


class Dictionary(NamedTuple):
    states: jax.Array  # (C, ds)
    actions: jax.Array  # (C, da)
    chol: jax.Array  # (C, C) lower factor of K_MM + jitter I, identity on padding
    count: jax.Array  # () int32

    @property
    def capacity(self) -> int:
        return self.states.shape[0]

    @property
    def mask(self) -> jax.Array:
        return jnp.arange(self.capacity) < self.count


class GrowthInfo(NamedTuple):
    added: jax.Array  # () int32 points added in this pass
    rejected_full: jax.Array  # () int32 novel points not added because the buffer was full
    candidates: jax.Array  # () int32 points that survived the batched pre-filter


def empty_dictionary(capacity: int, state_dim: int, action_dim: int, dtype=jnp.float32):
    """An empty dictionary of the given capacity (Algorithm 1 line 1)."""
    if capacity < 1:
        raise ValueError(f"dictionary capacity must be >= 1, got {capacity}")
    return Dictionary(
        states=jnp.zeros((capacity, state_dim), dtype),
        actions=jnp.zeros((capacity, action_dim), dtype),
        chol=jnp.eye(capacity, dtype=dtype),
        count=jnp.zeros((), jnp.int32),
    )


def dictionary_kernel(d: Dictionary, s, a, params: KernelParams, precision=HIGHEST):
    """Masked kernel columns ``k_M(x)`` of a batch, ``(B, ds), (B, da) -> (B, C)``."""
    k = product_gram(s, a, d.states, d.actions, params, precision)
    return jnp.where(d.mask[None, :], k, 0.0)


def ald_novelty(d: Dictionary, s, a, params: KernelParams, precision=HIGHEST) -> jax.Array:
    """ALD novelty delta of Eq. 19 for a batch against the current dictionary, ``(B,)``.

    An empty dictionary gives k(x, x) = 1 for every point.
    """
    k = dictionary_kernel(d, s, a, params, precision)  # (B, C)
    proj = solve_triangular(d.chol, k.T, lower=True)  # (C, B) = L^-1 k_M
    return 1.0 - jnp.sum(proj * proj, axis=0)


def grow_dictionary(
    d: Dictionary,
    s: jax.Array,
    a: jax.Array,
    valid: jax.Array,
    params: KernelParams,
    tol,
    jitter=1e-6,
    precision=HIGHEST,
) -> tuple[Dictionary, GrowthInfo]:
    """Algorithm 1 lines 7-15: offers samples to the dictionary in order.

    A sample is added when the dictionary is empty (line 8) or its novelty exceeds ``tol`` (line 13)
    and the buffer has room. When the buffer is full, novel samples are counted in
    ``GrowthInfo.rejected_full`` and nothing else changes.

    The pass is exact and costs O(B) per rejected sample and O(B^2) per added one (B = batch):

    1. Against the dictionary at the start of the pass (fixed during it), every candidate's
       projection ``P0 = L0^-1 k_M`` and novelty come from one batched triangular solve.
    2. What remains is ALD on the candidates under the conditional kernel
       ``R = K_BB - P0^T P0``; its Cholesky rows are built as points are added (an in-order
       incomplete Cholesky), and each addition lowers every later candidate's novelty by the
       square of its new coefficient. Novelty only falls, so the next candidate to add is simply the
       next one in order still above ``tol``: a rejected candidate costs nothing more.
    3. The added rows ``[P0^T, Lambda^T]`` are written into the global factor in one scatter.

    Args:
      d: the dictionary.
      s: ``(B, ds)`` sample states, in the order they were generated.
      a: ``(B, da)`` sample action codes.
      valid: ``(B,)`` bool, false for padding samples, which are never offered.
      params: kernel length scales.
      tol: the ALD threshold TOL.
      jitter: diagonal jitter of the Cholesky factor.
    Returns:
      The grown dictionary and a :class:`GrowthInfo`.
    """
    s, a, valid = jnp.asarray(s, d.states.dtype), jnp.asarray(a, d.actions.dtype), jnp.asarray(valid)
    b, c = s.shape[0], d.capacity
    count0 = d.count
    k0 = dictionary_kernel(d, s, a, params, precision)  # (B, C)
    p0 = solve_triangular(d.chol, k0.T, lower=True)  # (C, B), zero rows past count0
    kbb = product_gram(s, a, s, a, params, precision)  # (B, B)
    residual = kbb - jnp.matmul(p0.T, p0, precision=precision)  # conditional kernel R
    novelty0 = 1.0 - jnp.sum(p0 * p0, axis=0)
    index = jnp.arange(b)

    def next_candidate(novelty, last, n):
        eligible = valid & (index > last) & ((novelty > tol) | (count0 + n == 0))
        return jnp.argmax(eligible).astype(jnp.int32), jnp.any(eligible)

    def cond(carry):
        _, _, last, n, _ = carry
        _, found = next_candidate(carry[1], last, n)
        return found & (count0 + n < c)

    def body(carry):
        lam, novelty, last, n, order = carry
        j, _ = next_candidate(novelty, last, n)
        pivot = jnp.sqrt(jnp.maximum(novelty[j] + jitter, jitter))
        row = (residual[j] - jnp.matmul(lam[:, j], lam, precision=precision)) / pivot  # (B,)
        row = row.at[j].set(pivot)
        lam = lam.at[n].set(row)
        novelty = novelty - jnp.where(index > j, row * row, 0.0)
        return lam, novelty, j, n + 1, order.at[n].set(j)

    init = (jnp.zeros((b, b), d.chol.dtype), novelty0, jnp.array(-1, jnp.int32), jnp.zeros((), jnp.int32),
            jnp.zeros((b,), jnp.int32))
    lam, novelty, last, added, order = jax.lax.while_loop(cond, body, init)
    # Novel samples left over once the buffer is full (none if it is not full).
    rejected_full = jnp.sum(valid & (index > last) & (novelty > tol)).astype(jnp.int32)

    # Rows count0 + m (m < added) of the grown factor: [P0[:, order[m]]^T | lam[:m+1, order[m]]].
    m = jnp.arange(b)
    new_part = jnp.where(m[None, :] <= m[:, None], lam[:, order].T, 0.0)  # (B, B) lower
    rows = p0[:, order].T  # (B, C), zero past count0
    cols = count0 + m  # column of each new point
    rows = rows.at[m[:, None], cols[None, :]].add(new_part, mode="drop")
    targets = jnp.where(m < added, count0 + m, c)  # out of range: dropped
    new = Dictionary(
        states=d.states.at[targets].set(s[order], mode="drop"),
        actions=d.actions.at[targets].set(a[order], mode="drop"),
        chol=d.chol.at[targets].set(rows, mode="drop"),
        count=count0 + added,
    )
    return new, GrowthInfo(added, rejected_full, jnp.sum(valid & (novelty0 > tol)).astype(jnp.int32))
