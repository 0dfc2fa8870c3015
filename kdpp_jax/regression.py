"""The regression step of Algorithm 1 (line 20): a sparse kernel ridge solve for the dual weights.

Line 20 writes ``alpha = [K_MM + sigma^2 I]^-1 O Psi``, but O Psi holds one target per stored sample
(N of them) while K_MM is M x M, so the dimensions do not agree. We use the subset-of-regressors
(SoR, Nystrom) form that Eqs. 15-18 set up: with K ~= K_NM K_MM^-1 K_MN, kernel ridge regression on
all N samples restricted to functions spanned by the dictionary,

    min_alpha |K_NM alpha - O Psi|^2 + sigma^2 alpha^T K_MM alpha,

has the solution ``alpha = (K_MN K_NM + sigma^2 K_MM)^-1 K_MN O Psi``. It uses every stored sample
(as the paper's sample reuse requires) and costs O(N M^2), not O(N^3).

Numerically we never form that matrix. With the dictionary's Cholesky factor ``K_MM = L L^T`` and
``P = L^-1 K_MN`` (M x N), substituting ``alpha = L^-T beta`` gives the whitened system

    (P P^T + sigma^2 I) beta = P y,

whose eigenvalues are bounded below by sigma^2; it is factored by Cholesky (with jitter escalation
if the factorisation fails in low precision) and ``alpha`` recovered by one triangular solve. The
normal equations accumulate over chunks of samples, so memory is O(chunk x M + M^2).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from kdpp_jax.kernels import HIGHEST
from kdpp_jax.linalg import cholesky, factor_solve, lower_solve


class NormalEquations(NamedTuple):
    gram: jax.Array  # (C, C) P P^T
    rhs: jax.Array  # (C,) P y


class SolveInfo(NamedTuple):
    jitter: jax.Array  # () extra diagonal added to make the factorisation succeed
    ok: jax.Array  # () bool: factorisation finite


def zero_normal_equations(capacity: int, dtype=jnp.float32) -> NormalEquations:
    return NormalEquations(jnp.zeros((capacity, capacity), dtype), jnp.zeros((capacity,), dtype))


def whiten(chol, knm, precision=HIGHEST, solve: str = "xla") -> jax.Array:
    """``P = L^-1 K_MN`` ``(C, n)`` from ``knm (n, C)`` (:func:`kdpp_jax.linalg.lower_solve`)."""
    return lower_solve(chol, knm.T, precision, solve)


def normal_equations(chol, knm, y, precision=HIGHEST, solve: str = "xla") -> NormalEquations:
    """Whitened normal equations of one chunk of samples.

    Args:
      chol: ``(C, C)`` lower Cholesky factor of the dictionary's K_MM (identity on padding).
      knm: ``(n, C)`` kernel between samples and dictionary, zero in padded rows and columns.
      y: ``(n,)`` targets, zero in padded rows.
      precision, solve: the matmul precision and the triangular solve's form
        (:mod:`kdpp_jax.linalg`).
    Returns:
      ``P P^T`` and ``P y`` with ``P = L^-1 K_MN``.
    """
    p = whiten(chol, knm, precision, solve)  # (C, n)
    return NormalEquations(jnp.matmul(p, p.T, precision=precision), jnp.matmul(p, y, precision=precision))


def add_normal_equations(a: NormalEquations, b: NormalEquations) -> NormalEquations:
    return NormalEquations(a.gram + b.gram, a.rhs + b.rhs)


def factor_finite(chol) -> jax.Array:
    """Whether a Cholesky factor is finite, from its diagonal alone (C reads, not C^2): a failed
    factorisation is all NaN (XLA's, LAPACK's and cuSOLVER's) or NaN from the failing diagonal
    block on (the blocked forms of :mod:`kdpp_jax.linalg`), and a non-finite entry of row i
    makes ``L_ii = sqrt(A_ii - sum_k L_ik^2)`` non-finite too."""
    return jnp.all(jnp.isfinite(jnp.diagonal(chol)))


def cholesky_with_jitter(matrix, max_tries: int = 8, method: str = "xla", precision=HIGHEST,
                         scale=None, rebuild: Callable[[], jax.Array] | None = None):
    """Cholesky factor of an SPD matrix, adding diagonal jitter (1e-7, 1e-6, ... x ``scale``, by
    default the mean diagonal) until the factor is finite. Returns ``(L, SolveInfo)``; ``ok`` is
    false if every try failed (``max_tries = 0``: the first factorisation only). ``method`` is
    the factorisation's form (:func:`kdpp_jax.linalg.cholesky`, ``"in_place"`` included).

    ``rebuild``: a function that returns ``matrix`` again (rebuilding it from its data). With it
    the jittered tries, which run only if the first factorisation fails, factor ``rebuild()``
    instead of keeping ``matrix`` alive beside its factor: with ``"in_place"`` the dual
    baselines' N x N systems need about three N x N buffers instead of five
    (``docs/performance.md``)."""
    n = matrix.shape[0]
    scale = jnp.mean(jnp.diag(matrix)) if scale is None else jnp.asarray(scale, matrix.dtype)
    diag = jnp.arange(n)
    again = (lambda: matrix) if rebuild is None else rebuild

    chol0 = cholesky(matrix, precision, method)
    ok0 = factor_finite(chol0)
    if max_tries == 0:  # no retry loop, nor the buffers XLA gives it
        return chol0, SolveInfo(jnp.zeros((), matrix.dtype), ok0)

    def cond(carry):
        tries, _, _, ok = carry
        return (~ok) & (tries < max_tries)

    def body(carry):
        tries, _, _, _ = carry
        jitter = scale * 10.0 ** (tries.astype(matrix.dtype) - 7.0)
        chol = cholesky(again().at[diag, diag].add(jitter), precision, method)
        return tries + 1, jitter, chol, factor_finite(chol)

    _, jitter, chol, ok = jax.lax.while_loop(
        cond, body, (jnp.zeros((), jnp.int32), jnp.zeros((), matrix.dtype), chol0, ok0))
    return chol, SolveInfo(jitter, ok)


def whitened_gram(chol, knm, precision=HIGHEST, solve: str = "xla") -> jax.Array:
    """``P P^T`` of one chunk of samples, ``P = L^-1 K_MN`` (:func:`normal_equations` without y)."""
    p = whiten(chol, knm, precision, solve)  # (C, n)
    return jnp.matmul(p, p.T, precision=precision)


def factor_system(gram, sigma, method: str = "xla", precision=HIGHEST,
                  slots: int | None = None) -> tuple[jax.Array, SolveInfo]:
    """Cholesky factor of ``P P^T + sigma^2 I`` (with jitter escalation): the system matrix does
    not depend on the targets, so one factor serves every sweep of an iteration. ``method``: the
    factorisation's form (:func:`kdpp_jax.linalg.cholesky`).

    The jitter steps are the system's mean diagonal over ``slots`` slots (default: its own size).
    A leading block of a padded system passes the whole capacity, so that its steps are the whole
    system's (padded slots have ``P P^T = 0``, diagonal ``sigma^2``) and the block's factor is the
    whole one's leading block, jitter included."""
    c = gram.shape[0]
    system = gram + jnp.square(sigma) * jnp.eye(c, dtype=gram.dtype)
    scale = None
    if slots is not None:
        scale = (jnp.trace(gram) + slots * jnp.square(sigma)) / slots
    return cholesky_with_jitter(system, method=method, precision=precision, scale=scale)


def dual_weights(chol, factor, rhs, precision=HIGHEST, solve: str = "xla",
                 inv=None) -> jax.Array:
    """``alpha = L^-T (P P^T + sigma^2 I)^-1 P y`` from the factor of :func:`factor_system`;
    ``solve``: the triangular solves' form (:mod:`kdpp_jax.linalg`); ``inv``: ``L^-1``, if
    formed (:func:`kdpp_jax.linalg.lower_inverse`), for the last step."""
    beta = lower_solve(factor, lower_solve(factor, rhs, precision, solve), precision, solve,
                       transpose=True)
    return factor_solve(chol, beta, precision, solve, transpose=True, inv=inv)


def solve_dual_weights(chol, eqs: NormalEquations, sigma, precision=HIGHEST, solve: str = "xla",
                       factor: str = "xla") -> tuple[jax.Array, SolveInfo]:
    """Dual weights ``alpha = (K_MN K_NM + sigma^2 K_MM)^-1 K_MN y`` from whitened normal equations.

    Padded dictionary slots get ``alpha = 0`` (their rows of ``P`` are zero). ``solve`` and
    ``factor`` are the forms of the triangular solves and of the factorisation
    (:mod:`kdpp_jax.linalg`).
    """
    fac, info = factor_system(eqs.gram, sigma, factor, precision)
    return dual_weights(chol, fac, eqs.rhs, precision, solve), info


def relative_fit_residual(chol, eqs: NormalEquations, alpha, target_sq) -> jax.Array:
    """``|K_NM alpha - y| / |y|`` from the normal equations alone (no second pass over samples):
    with ``beta = L^T alpha``, ``|K_NM alpha - y|^2 = beta^T P P^T beta - 2 beta^T P y + y^T y``."""
    dot = lambda x, y: jnp.matmul(x, y, precision=HIGHEST)  # noqa: E731
    beta = dot(chol.T, alpha)
    sq = dot(beta, dot(eqs.gram, beta)) - 2.0 * dot(beta, eqs.rhs) + target_sq
    return jnp.sqrt(jnp.maximum(sq, 0.0) / jnp.maximum(target_sq, jnp.finfo(alpha.dtype).tiny))


def subset_of_regressors_solve(chol, knm, y, sigma, precision=HIGHEST):
    """One-shot SoR solve (all samples in one chunk); see the module docstring."""
    return solve_dual_weights(chol, normal_equations(chol, knm, y, precision), sigma)
