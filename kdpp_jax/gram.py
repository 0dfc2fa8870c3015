"""The whitened Gram matrix ``G = P P^T`` of line 20 over every stored sample, kept across iterations.

Line 20's system (:mod:`kdpp_jax.regression`) is ``(P P^T + sigma^2 I) beta = P y`` with
``P = L^-1 K_MN``: N stored samples against the M dictionary points, ``K_MM = L L^T``. Only ``y``
(the DPP targets) changes with alpha; ``P P^T`` changes only because samples and dictionary points
are added, and both are appends:

* a new sample adds one column ``p = L^-1 k_M(x)`` to P, so ``G += p p^T``;
* a new dictionary point appends a row to L (:mod:`kdpp_jax.dictionary`), so the rows of P of the
  points already there do not change and only the new points' rows of P, and their blocks of G,
  are new.

So G is kept in the learner state and updated in O(N C dM + C^2 dN) per iteration (dM new points,
dN new samples, C the capacity) instead of recomputed in O(N C^2). For a block of new points with
rows ``[B, D]`` of L (B against the old points, D lower, the new points among themselves), their
rows of P are ``D^-1 X`` with ``X = K_RN - B P_old = K_RN - V^T K_MN``, ``V = L^-T B^T``; then

    Z = D^-1 X,        G[R, R] = Z Z^T,        G[old, R] = P_old Z^T = L_old^-1 (K_MN Z^T).

``X`` and ``Z`` are formed directly (not as differences or transforms of Gram blocks). With the
factor's inverse kept (``run.gram_inverse``), ``Z`` is read off it instead: the new points' rows of
P are those rows of ``L^-1`` times ``K_MN`` (:func:`gram_extension_terms_by_inverse`), one product
per chunk with no ``V``, no ``X`` and no solve against ``D``. The update is exact in exact
arithmetic: :func:`stored_gram`, the full recomputation,
is its reference (tested). G is saved in checkpoints (it is the size of the factor L, which is
saved too), so that a resumed run repeats the uninterrupted one exactly.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.scipy.linalg import solve_triangular

from kdpp_jax.dictionary import Dictionary
from kdpp_jax.kernels import HIGHEST, KernelParams, action_gram, state_gram
from kdpp_jax.linalg import factor_rows, factor_solve
from kdpp_jax.regression import whitened_gram
from kdpp_jax.samples import SampleStore, filled_chunks, store_chunk

#: new dictionary points per step of :func:`extend_gram`: the work follows the points actually
#: added (the loop runs ceil(dM / GRAM_BLOCK) steps), not the number of candidates offered
GRAM_BLOCK = 128


def cross_and_own_gram(k, z, precision=HIGHEST):
    """``(k Z^T, Z Z^T)`` of one chunk, as two products. XLA's GPU dot merger would otherwise
    join them, as they share ``Z^T``, into one product of ``[k; Z]``, which first copies ``k``
    (C x n) into the concatenation: 0.10-0.13 ms of a hand-size update and 1.08 ms of an
    iteration of ten arm4 seeds (H100 and H200 profiles). An optimisation barrier on the second
    product's ``Z`` is the same value under another name, so the two products share no operand
    and stay apart; the barrier itself runs nothing. Ten arm4 seeds took 25.7 against 28.0 ms an
    iteration with it (docs/performance.md, "The dot merger's copy")."""
    zb = jax.lax.optimization_barrier(z)
    return (jnp.matmul(k, z.T, precision=precision),
            jnp.matmul(zb, zb.T, precision=precision))


def masked_action_gram(d: Dictionary, action_codes, params: KernelParams, precision=HIGHEST):
    """``k_a(a, a~_m)`` for every action code against the dictionary, zero on padding, ``(A, C)``."""
    return jnp.where(d.mask[None, :], action_gram(action_codes, d.actions, params, precision), 0.0)


def sample_kernel(d: Dictionary, ka, obs, action, valid, params: KernelParams, precision=HIGHEST):
    """``k([s_n, a_n], x~_m)`` of a chunk of samples against the dictionary, ``(n, C)``; zero in
    invalid rows and padded columns (``ka`` from :func:`masked_action_gram`)."""
    ks = state_gram(obs, d.states, params, precision)
    return jnp.where(valid[:, None], ks * ka[action], 0.0)


def sample_kernel_columns(d: Dictionary, ka_t, obs, action, valid, params: KernelParams,
                          precision=HIGHEST):
    """:func:`sample_kernel` built as its transpose, ``(C, n)``, the dictionary along the rows
    (``ka_t`` the ``(C, A)`` transpose of :func:`masked_action_gram`): the orientation in which
    XLA's CPU matmul multiplies chunks fast (docs/performance.md, "KLSPI's system build")."""
    ks = state_gram(d.states, obs, params, precision)
    return jnp.where(valid[None, :], ks * ka_t[:, action], 0.0)


def fold_chunks(store: SampleStore, chunk_size: int, fn, init):
    """``carry = fn(carry, i)`` over the chunks that hold samples (a while loop over
    ``ceil(count / chunk)`` of them), memory O(chunk x C)."""
    num_chunks = filled_chunks(store, chunk_size)
    _, carry = jax.lax.while_loop(lambda c: c[0] < num_chunks, lambda c: (c[0] + 1, fn(c[1], c[0])),
                                  (jnp.zeros((), jnp.int32), init))
    return carry


def stored_gram(d: Dictionary, store: SampleStore, action_codes, params: KernelParams,
                chunk_size: int, precision=HIGHEST, solve: str = "xla") -> jax.Array:
    """``P P^T`` over every stored sample, recomputed from scratch (streamed over chunks)."""
    ka = masked_action_gram(d, action_codes, params, precision)

    def fn(gram, i):
        obs, act, _, _, valid = store_chunk(store, i, chunk_size)
        knm = sample_kernel(d, ka, obs, act, valid, params, precision)
        return gram + whitened_gram(d.chol, knm, precision, solve)

    return fold_chunks(store, chunk_size, fn, jnp.zeros((d.capacity, d.capacity), d.chol.dtype))


def gram_extension_terms(d: Dictionary, start, store: SampleStore, action_codes,
                         params: KernelParams, chunk_size: int, block: int, precision=HIGHEST,
                         solve: str = "xla"):
    """The sums over stored samples that a block of new points needs: ``K_MN Z^T`` (C, block)
    over the points before ``start`` and ``Z Z^T`` (block, block), where ``Z = D^-1 X`` are the
    new points' rows of P (module docstring). Sums over samples, so a sharded store adds them
    over devices. With the factor's inverse kept, :func:`gram_extension_terms_by_inverse`
    computes the same sums with products only."""
    idx, valid, b, dd = factor_rows(d.chol, d.count, start, block)
    # (block, C) = (L^-T B^T)^T, 0 from start
    vt = factor_solve(d.chol, b.T, precision, solve, transpose=True).T
    ka = masked_action_gram(d, action_codes, params, precision).T  # (C, A)
    old = jnp.arange(d.capacity) < start

    # Each chunk's kernel is made as (C, n), the dictionary along the rows, so that every product
    # below is A B or A B^T of row-major blocks: XLA's CPU matmul ran A^T B of the (n, C) blocks
    # 1.7-1.8x slower at these shapes (n 2048, C 4096, 128 new points; docs/performance.md,
    # "KLSPI's system build").
    def fn(carry, i):
        y, zz = carry
        obs, act, _, _, ok = store_chunk(store, i, chunk_size)
        kmn = sample_kernel_columns(d, ka, obs, act, ok, params, precision)  # (C, n)
        k_old = jnp.where(old[:, None], kmn, 0.0)
        k_new = jnp.where(valid[:, None], jnp.take(kmn, idx, axis=0, mode="fill", fill_value=0.0),
                          0.0)
        x = k_new - jnp.matmul(vt, k_old, precision=precision)  # (block, n) = X
        # Z Z^T from Z itself (not D^-1 X X^T D^-T): a Gram of one computed factor stays PSD
        z = solve_triangular(dd, x, lower=True)  # (block, n) = Z
        kz, own = cross_and_own_gram(k_old, z, precision)
        return y + kz, zz + own

    dtype = d.chol.dtype
    init = (jnp.zeros((d.capacity, block), dtype), jnp.zeros((block, block), dtype))
    return fold_chunks(store, chunk_size, fn, init)


def gram_extension_terms_by_inverse(d: Dictionary, start, store: SampleStore, action_codes,
                                    params: KernelParams, chunk_size: int, block: int, inv,
                                    precision=HIGHEST):
    """:func:`gram_extension_terms` from ``inv = L^-1`` of ``d``'s factor: the new points' rows of
    P are ``Z = inv[R] K_MN``, rows ``R = start .. start + block`` of the inverse (zero past
    ``d.count``), so each chunk costs one ``(block, C) x (C, n)`` product for ``Z`` and one
    ``(C, n) x (n, block)`` for ``K_MN Z^T``. Here ``K_MN Z^T`` runs over every point, not only
    those before ``start`` (:func:`gram_with_new_points` reads only its rows before ``start``,
    through the inverse's leading rows, which are zero from ``start`` on), so nothing is masked per
    chunk."""
    idx = start + jnp.arange(block, dtype=jnp.int32)
    valid = idx < d.count
    rows = jnp.where(valid[:, None], jnp.take(inv, idx, axis=0, mode="fill", fill_value=0.0), 0.0)
    ka = masked_action_gram(d, action_codes, params, precision).T  # (C, A)

    def fn(carry, i):
        y, zz = carry
        obs, act, _, _, ok = store_chunk(store, i, chunk_size)
        kmn = sample_kernel_columns(d, ka, obs, act, ok, params, precision)  # (C, n)
        z = jnp.matmul(rows, kmn, precision=precision)  # (block, n) = Z
        kz, own = cross_and_own_gram(kmn, z, precision)
        return y + kz, zz + own

    dtype = d.chol.dtype
    init = (jnp.zeros((d.capacity, block), dtype), jnp.zeros((block, block), dtype))
    return fold_chunks(store, chunk_size, fn, init)


def gram_with_new_points(gram, d: Dictionary, start, kz, zz, block: int, precision=HIGHEST,
                         solve: str = "xla", inv=None):
    """G with the rows and columns of the points ``start .. start + block`` filled in, from the
    sums of :func:`gram_extension_terms` (rows of points past ``d.count`` stay zero)."""
    idx = start + jnp.arange(block, dtype=jnp.int32)
    old = jnp.arange(d.capacity) < start
    # P_old Z^T: the rows from start on are masked; kz is zero from start on, or (with ``inv``)
    # the inverse's rows before start are zero from start on
    cross = jnp.where(old[:, None], factor_solve(d.chol, kz, precision, solve, inv=inv), 0.0)
    rows = cross.T.at[:, idx].set(0.5 * (zz + zz.T), mode="drop")  # (block, C)
    gram = gram.at[idx].set(rows, mode="drop")
    return gram.at[:, idx].set(rows.T, mode="drop")


def extend_gram(gram, d: Dictionary, start, store: SampleStore, action_codes,
                params: KernelParams, chunk_size: int, precision=HIGHEST, block: int = GRAM_BLOCK,
                sum_fn=lambda x: x, solve: str = "xla", inv=None):
    """G over ``store`` for the dictionary ``d``, from G for its first ``start`` points: the new
    points are taken ``block`` at a time. ``sum_fn`` adds the per-sample sums over devices.
    ``inv``: ``L^-1`` of ``d``'s factor, if formed: every solve against the factor is then a
    product with it."""

    def body(carry):
        at, g = carry
        if inv is None:
            terms = gram_extension_terms(d, at, store, action_codes, params, chunk_size, block,
                                         precision, solve)
        else:
            terms = gram_extension_terms_by_inverse(d, at, store, action_codes, params,
                                                    chunk_size, block, inv, precision)
        y, xx = sum_fn(terms)
        return at + block, gram_with_new_points(g, d, at, y, xx, block, precision, solve, inv)

    start = jnp.asarray(start, jnp.int32)
    _, gram = jax.lax.while_loop(lambda c: c[0] < d.count, body, (start, gram))
    return gram
