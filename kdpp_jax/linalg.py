"""Triangular solves against the dictionary's Cholesky factor, in one of two forms.

Every ``L^-1 B`` and ``L^-T B`` of the learner with a wide ``B`` (the candidates of a growth pass,
a chunk of stored samples, a block of new points) goes through :func:`lower_solve`:

* ``"xla"``: one triangular solve (LAPACK on the CPU, cuBLAS on a GPU);
* ``"blocked"``: blocked substitution, block i of the result ``L_ii^-1 (B_i - L_i,<i X_<i)``
  (forward) or ``L_ii^-T (B_i - L_>i,i^T X_>i)`` (backward, for ``L^T``). All but
  ``C x block x n`` of the ``C^2 n`` FLOPs are matmuls; only the ``block x block`` diagonal
  solves are triangular solves. The arithmetic is that of any blocked triangular solve (no
  inverse is formed), so the two forms agree to rounding (tested).

Why a second form: on an H100 the float64 update's narrow triangular solves ran at 1.4 TFLOP/s
(``docs/performance.md``, "One learning update"), against 55 for float64 matmuls, and a triangular
solve has no precision argument, so a float32 dot algorithm (``kdpp_jax.kernels``) cannot put it
on the tensor cores. The blocked form moves the bulk into matmuls at the run's precision. It is
chosen by ``run.triangular_solve`` and always with a float32 dot algorithm; ``"xla"`` stays the
default until the GPU figures say otherwise. The Python loop over the ``C / block`` steps is
unrolled (static slices), so it is built for a fixed capacity.

A vector ``B`` (the regression's solves against the system's factor) of the ``"xla"`` form is, in
a vmapped batch of factors on a GPU (seeds), :func:`block_substitution` (diagonal blocks'
inverses, then two matrix-vector products a block), where a batched triangular solve is
latency-bound (:func:`vector_solve`, :data:`VECTOR_SOLVE_BLOCKS`).

:func:`cholesky` is the same choice for the factor of the ``C x C`` system (``run.cholesky``):
XLA's one call (LAPACK ``potrf``, cuSOLVER on a GPU), a blocked left-looking factorisation
(``"blocked"``) whose ``C^3 / 3`` FLOPs are matmuls but for the ``block x block`` diagonal
factors and the panel solves against them, or a right-looking one (``"right_looking"``,
:func:`right_looking_cholesky_by_products`) whose panels are products with the diagonal blocks'
inverses, so that only the diagonal blocks are not matmuls. Why: with seeds vmapped, XLA
factors a batch of large matrices, and a batched factorisation routine is built for small ones;
the blocked forms make the batch a batched matmul. ``"xla"`` stays the default until a GPU says otherwise.
:data:`BATCH_FORMS` can give a vmapped batch of systems another form than one system's (for the
factor and for the products with a kept inverse; :func:`split_by_batching`), empty until measured.

:func:`lower_inverse` forms ``L^-1`` itself (recursive halving, nearly all matmuls), so that the
many solves of one float64 update against one factor become products with it
(:func:`factor_solve` with ``inv``; ``run.gram_inverse``), and :func:`extend_lower_inverse` adds
the rows of points appended to the factor to a kept inverse: what the learner does each iteration
(on an H200, 0.95 ms against 3.48 ms from scratch at the hand's 4096 slots; off by default for
the C x C array it keeps per seed).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.scipy.linalg import solve_triangular

from kdpp_jax.kernels import HIGHEST

#: the forms :func:`lower_solve` takes (``run.triangular_solve``)
TRIANGULAR_SOLVES = ("xla", "blocked")
#: the forms :func:`cholesky` takes (``run.cholesky``)
CHOLESKY_FORMS = ("xla", "blocked", "right_looking")
#: rows of L per step of the blocked forms
SOLVE_BLOCK = 256


def _blocks(c: int, block: int | None):
    block = SOLVE_BLOCK if block is None else block
    return [(s, min(s + block, c)) for s in range(0, c, block)]


def _diagonal_solve(chol, b, i, start, stop, transpose, precision, inverses):
    """Block i's diagonal step of a blocked substitution: a triangular solve against
    ``L[start:stop, start:stop]`` (``inverses`` None), else the product with that block's inverse
    from :func:`diagonal_block_inverses`."""
    if inverses is None:
        return solve_triangular(chol[start:stop, start:stop], b, lower=True,
                                trans=1 if transpose else 0)
    full, rest = inverses
    inv = full[i] if i < full.shape[0] else rest
    return jnp.matmul(inv.T if transpose else inv, b, precision=precision)


def blocked_lower_solve(chol, rhs, precision=HIGHEST, block: int | None = None,
                        inverses=None) -> jax.Array:
    """``L^-1 B`` for lower-triangular ``L (C, C)`` and ``B (C, n)`` or ``(C,)``, by blocked
    forward substitution with the off-diagonal products as matmuls at ``precision``; the
    diagonal blocks solved, or multiplied by their ``inverses`` (:func:`diagonal_block_inverses`
    of the same ``block``)."""
    parts = []
    for i, (start, stop) in enumerate(_blocks(chol.shape[0], block)):
        b = rhs[start:stop]
        if parts:
            b = b - jnp.matmul(chol[start:stop, :start], jnp.concatenate(parts, axis=0),
                               precision=precision)
        parts.append(_diagonal_solve(chol, b, i, start, stop, False, precision, inverses))
    return jnp.concatenate(parts, axis=0)


def blocked_lower_transposed_solve(chol, rhs, precision=HIGHEST, block: int | None = None,
                                   inverses=None) -> jax.Array:
    """``L^-T B`` for lower-triangular ``L (C, C)`` and ``B (C, n)`` or ``(C,)``, by blocked
    backward substitution with the off-diagonal products as matmuls at ``precision``
    (``inverses`` as in :func:`blocked_lower_solve`)."""
    c = chol.shape[0]
    edges = _blocks(c, block)
    parts = []  # the solved blocks, last first
    for i in reversed(range(len(edges))):
        start, stop = edges[i]
        b = rhs[start:stop]
        if parts:
            below = jnp.concatenate(parts[::-1], axis=0)  # rows stop .. C of the result
            b = b - jnp.matmul(chol[stop:, start:stop].T, below, precision=precision)
        parts.append(_diagonal_solve(chol, b, i, start, stop, True, precision, inverses))
    return jnp.concatenate(parts[::-1], axis=0)


def uses_blocked(precision, method: str) -> bool:
    """Whether :func:`lower_solve` takes the blocked form for this precision and method."""
    if method not in TRIANGULAR_SOLVES:
        raise ValueError(f"triangular solve must be one of {TRIANGULAR_SOLVES}, got {method!r}")
    return method == "blocked" or isinstance(precision, jax.lax.DotAlgorithmPreset)


#: where a vector solve (``B (C,)``, the system's and alpha's solves of the regression) of the
#: ``"xla"`` form is :func:`block_substitution` instead of one triangular solve, per backend and
#: for ``"batched"`` systems (a vmapped batch of factors, as ten seeds are) or ``"single"`` ones:
#: ``(largest order C, diagonal block rows)`` pairs, the first whose order holds C; none listed,
#: one triangular solve. cuBLAS's batched vector triangular solve is latency-bound far beyond one
#: solve: on one NVIDIA H100 (jax 0.11.2, float64, ``L^-T L^-1 b`` as the system's solve,
#: queued; ``docs/performance.md``, "Vector solves by diagonal-block inverses") ten seeds at
#: C = 1792 took 3.44 ms as batched triangular solves, 0.49 ms in 128-row blocks, 0.66 in 256,
#: the same error against numpy (9e-15); end to end, ten ``configs/arm4.toml`` seeds with
#: ``gram_inverse`` took 27.9 against 31.0 ms an iteration on an H200. For one system the blocks
#: gained at most 0.18 ms alone (H100, C = 4096: 0.70 against 0.52 ms in 256-row blocks; 0.29
#: against 0.28 at C = 1792) and lost end to end: the hand-size update took 12.8-13.0 ms queued
#: with them against 11.6-12.2 without on an H200. So a single system keeps one solve. None on
#: the CPU, where LAPACK's one solve was faster (0.26 against 0.78 ms in 128-row blocks at C = 256,
#: 2-core AMD EPYC, ``bench.py --quick``).
VECTOR_SOLVE_BLOCKS = {"gpu": {"batched": ((2048, 128), (1 << 62, 256))}}


def vector_solve_block(c: int, batched: bool = False) -> int | None:
    """The diagonal block rows of :func:`block_substitution` for a vector solve of order ``c``
    on the default backend, of a batch of systems or of one (:data:`VECTOR_SOLVE_BLOCKS`), or
    None: one triangular solve (also where ``c`` is under two blocks)."""
    rules = VECTOR_SOLVE_BLOCKS.get(jax.default_backend(), {})
    for top, block in rules.get("batched" if batched else "single", ()):
        if c <= top:
            return block if c >= 2 * block else None
    return None


def diagonal_block_inverses(chol, block: int) -> tuple[jax.Array, jax.Array | None]:
    """Inverses of a lower factor's diagonal blocks of ``block`` rows: the whole blocks' stacked
    ``(C // block, block, block)`` (one batched solve against the identity) and the last, shorter
    block's (None where ``block`` divides C)."""
    c = chol.shape[0]
    whole = c // block
    diag = jnp.stack([chol[s:s + block, s:s + block] for s in range(0, whole * block, block)])
    eye = jnp.broadcast_to(jnp.eye(block, dtype=chol.dtype), diag.shape)
    full = solve_triangular(diag, eye, lower=True)
    rest = None
    if whole * block < c:
        tail = chol[whole * block:, whole * block:]
        rest = solve_triangular(tail, jnp.eye(tail.shape[0], dtype=chol.dtype), lower=True)
    return full, rest


def block_substitution(chol, rhs, block: int, transpose: bool = False,
                       precision=HIGHEST) -> jax.Array:
    """``L^-1 b`` (``L^-T b`` with ``transpose``) for a lower ``L (C, C)`` and a vector
    ``b (C,)``, by the blocked substitution (:func:`blocked_lower_solve`, its transpose) over
    diagonal blocks of ``block`` rows whose inverses are formed first
    (:func:`diagonal_block_inverses`): two matrix-vector products a block, ``C / block`` steps
    instead of a solve's C. The products with the blocks' inverses round like a substitution
    within each block (error bound of the order of ``cond(D_i)`` times the rounding unit; tested
    against numpy in float64 and float32)."""
    solve = blocked_lower_transposed_solve if transpose else blocked_lower_solve
    return solve(chol, rhs, precision, block, diagonal_block_inverses(chol, block))


def split_by_batching(single, batched, shared_first=None):
    """``f(*arrays)`` that is ``single(*arrays)`` where nothing is vmapped and, vmapped over a
    batch of any of its arguments, ``jax.vmap(batched)`` over all of them (the unbatched ones
    broadcast), told apart by ``jax.custom_batching.custom_vmap``: a batch of seeds' systems may
    want another form than one system (:data:`VECTOR_SOLVE_BLOCKS`, :data:`BATCH_FORMS`).
    ``shared_first(first, *batched_rest)``, if given, is the batch's form where the first
    argument is not batched (one factor against a batch of right-hand sides). One array out."""

    @jax.custom_batching.custom_vmap
    def f(*args):
        return single(*args)

    @f.def_vmap
    def rule(axis_size, in_batched, *args):  # called with one argument batched, at least
        spread = [a if b else jnp.broadcast_to(a, (axis_size,) + a.shape)
                  for a, b in zip(args, in_batched)]
        if shared_first is not None and not in_batched[0]:
            return shared_first(args[0], *spread[1:]), True
        return jax.vmap(batched)(*spread), True

    return f


def vector_solve(chol, rhs, transpose: bool = False, precision=HIGHEST) -> jax.Array:
    """``L^-1 b`` (``L^-T b`` with ``transpose``) for a lower ``L (C, C)`` and ``b (C,)``: one
    triangular solve, or :func:`block_substitution` where :func:`vector_solve_block` names a
    block, and, vmapped, the backend's rule for a batch: a batch of factors by the batched rule
    (:func:`split_by_batching` tells the two apart), one factor against a batch of vectors as one
    solve against the matrix of them."""
    c = chol.shape[0]
    single, batch = vector_solve_block(c), vector_solve_block(c, batched=True)
    trans = 1 if transpose else 0

    def one(l, b, block):
        if block is None:
            return solve_triangular(l, b, lower=True, trans=trans)
        return block_substitution(l, b, block, transpose, precision)

    if single == batch:  # the same form either way: batched as JAX batches it
        return one(chol, rhs, single)
    return split_by_batching(
        lambda l, b: one(l, b, single), lambda l, b: one(l, b, batch),
        shared_first=lambda l, b: solve_triangular(l, b.T, lower=True, trans=trans).T,
    )(chol, rhs)


def lower_solve(chol, rhs, precision=HIGHEST, method: str = "xla",
                transpose: bool = False) -> jax.Array:
    """``L^-1 B`` (or ``L^-T B`` with ``transpose``) for the dictionary's lower factor ``L`` and
    ``B (C, n)`` (or ``(C,)``): the form ``method`` names, the blocked one with a float32 dot
    algorithm as ``precision`` (module docstring). A vector in the ``"xla"`` form is
    :func:`vector_solve`."""
    if not uses_blocked(precision, method):
        if rhs.ndim == 1:
            return vector_solve(chol, rhs, transpose, precision)
        return solve_triangular(chol, rhs, lower=True, trans=1 if transpose else 0)
    solve = blocked_lower_transposed_solve if transpose else blocked_lower_solve
    if rhs.ndim == 1:
        return solve(chol, rhs[:, None], precision)[:, 0]
    return solve(chol, rhs, precision)


#: rows of the diagonal blocks :func:`lower_inverse` inverts by a solve against the identity
INVERSE_LEAF = 256


def lower_inverse(chol, precision=HIGHEST, method: str = "xla",
                  leaf: int | None = None) -> jax.Array:
    """``L^-1`` of a lower factor ``L (C, C)``, by recursive halving:
    ``[[A, 0], [B, D]]^-1 = [[A^-1, 0], [-D^-1 B A^-1, D^-1]]``, the two products as matmuls at
    ``precision`` and the diagonal blocks of at most ``leaf`` rows inverted by one solve against
    the identity (the form ``method`` names). About ``C^3 / 3`` FLOPs, nearly all in matmuls,
    against ``C^3`` for one solve against the whole identity (:func:`lower_inverse_by_solve`).

    For many solves against one factor (the float64 update, ``run.gram_inverse``): each is then
    one matmul (:func:`inverse_solve`), which a GPU runs at its matmul rate where a narrow
    triangular solve ran at a few TFLOP/s. The products with a triangular factor's inverse have a
    forward error bound of the order of a substitution's, ``cond(L)`` times the rounding unit
    (the learner's L is that of ``K_MM + jitter I``: ``cond(L)^2 = cond(K_MM)``); tested against
    the solves and numpy's inverse in float64."""
    leaf = INVERSE_LEAF if leaf is None else int(leaf)
    c = chol.shape[0]
    if c <= leaf:
        return lower_inverse_by_solve(chol, precision, method)
    h = -(-(c // 2) // 32) * 32 if c >= 64 else c // 2  # the split, a multiple of 32 if it can be
    a_inv = lower_inverse(chol[:h, :h], precision, method, leaf)
    d_inv = lower_inverse(chol[h:, h:], precision, method, leaf)
    low = -jnp.matmul(d_inv, jnp.matmul(chol[h:, :h], a_inv, precision=precision),
                      precision=precision)
    top = jnp.concatenate([a_inv, jnp.zeros((h, c - h), chol.dtype)], axis=1)
    return jnp.concatenate([top, jnp.concatenate([low, d_inv], axis=1)], axis=0)


def factor_rows(chol, count, start, block: int):
    """Rows ``start .. start + block`` of a lower factor ``L (C, C)`` of ``count`` rows (the rest
    padding) as ``(idx, valid, B, D)``: ``B (block, C)`` against the rows before ``start`` (zero
    elsewhere), ``D (block, block)`` lower among these rows, the identity where a row is past
    ``count``; ``valid`` marks the rows before ``count``."""
    idx = start + jnp.arange(block, dtype=jnp.int32)
    valid = idx < count
    rows = jnp.take(chol, idx, axis=0, mode="fill", fill_value=0.0)  # (block, C)
    b = jnp.where(valid[:, None] & (jnp.arange(chol.shape[0])[None, :] < start), rows, 0.0)
    dd = jnp.take(rows, idx, axis=1, mode="fill", fill_value=0.0)
    dd = jnp.where(valid[:, None] & valid[None, :], dd, jnp.eye(block, dtype=rows.dtype))
    return idx, valid, b, dd


def extend_lower_inverse(inv, chol, start, count, block: int, precision=HIGHEST,
                         method: str = "xla") -> jax.Array:
    """``L^-1`` of a lower factor ``L (C, C)`` whose rows ``start .. count`` are new, from
    ``inv``, whose leading ``start`` rows are those of the inverse of ``L``'s leading block and
    whose rows from ``count`` on are the identity's, as ``L``'s are (the dictionary pads its
    factor so; the rows between are overwritten, those from ``count`` on may be too, with the
    identity's).

    The leading block of a lower factor's inverse is the inverse of its leading block, so only
    the new rows are computed: ``block`` at a time (a while loop of ``ceil((count - start) /
    block)`` steps), rows ``[B, D]`` of ``L`` (``B`` against the rows before, ``D`` lower among
    themselves) give the rows ``[-D^-1 B A^-1, D^-1]`` of the inverse, ``A^-1`` the rows before:
    one ``(block, C) x (C, C)`` matmul at ``precision`` and a ``block``-row inverse by a solve
    against the identity (the form ``method`` names). It is :func:`lower_inverse`'s recursion
    with the splits where the dictionary grew, about ``2 C^2`` FLOPs per new row instead of
    ``C^3 / 3`` for the whole inverse; the two agree to rounding (tested)."""

    def body(carry):
        at, m = carry
        idx, _, b, dd = factor_rows(chol, count, at, block)
        d_inv = lower_inverse_by_solve(dd, precision, method)
        # B is zero from ``at`` on and the rows of m before ``at`` are zero from ``at`` on (lower
        # triangular), so the product reads only the inverse of the rows before
        low = -jnp.matmul(d_inv, jnp.matmul(b, m, precision=precision), precision=precision)
        new = low.at[:, idx].set(d_inv, mode="drop")
        return at + block, m.at[idx].set(new, mode="drop")

    start = jnp.asarray(start, jnp.int32)
    _, inv = jax.lax.while_loop(lambda cr: cr[0] < count, body, (start, inv))
    return inv


def lower_inverse_by_solve(chol, precision=HIGHEST, method: str = "xla") -> jax.Array:
    """``L^-1`` by one solve against the identity (:func:`lower_solve`, the form ``method``)."""
    return lower_solve(chol, jnp.eye(chol.shape[0], dtype=chol.dtype), precision, method)


#: row blocks of :func:`lower_triangular_product` where :func:`inverse_solve` is not told: 4 on
#: the CPU (10 of 16 block products, (4 + 1) / 8 of the FLOPs; on a 2-core AMD EPYC, float64,
#: C = 2048, n = 1000, ``bench.py --parts linalg --sizes "arm 1 seed"``: 85.5 ms in 4 blocks
#: against 121.6 ms for one product), 1 (one matmul) elsewhere: on an H100 the smaller products
#: run further from the matmul rate (the hand-size update 11.43-11.47 against 11.10-11.14 ms
#: queued in 4 blocks, 2026-12-23). Chosen by ``jax.default_backend()``
INVERSE_PARTS = {"cpu": 4}


def inverse_parts(batched: bool = False) -> int:
    """:data:`INVERSE_PARTS` for the default backend (1 where it names none), or, ``batched``,
    :data:`BATCH_FORMS`' ``"inverse_parts"`` for a vmapped batch of inverses where it names one."""
    single = INVERSE_PARTS.get(jax.default_backend(), 1)
    return batch_form("inverse_parts", single) if batched else single


#: forms a vmapped batch of systems (seeds) takes instead of one system's, per backend (none
#: listed: the one system's form, batched as JAX batches it): ``"cholesky"``, a form of
#: :data:`CHOLESKY_FORMS` for :func:`cholesky`'s ``"xla"`` form, and ``"inverse_parts"``, the
#: row blocks of :func:`inverse_solve`'s products. Told apart by :func:`split_by_batching`.
BATCH_FORMS: dict[str, dict] = {}


def batch_form(name: str, default):
    """:data:`BATCH_FORMS`' ``name`` on the default backend, else ``default``."""
    return BATCH_FORMS.get(jax.default_backend(), {}).get(name, default)


def lower_triangular_product(lower, rhs, precision=HIGHEST, parts: int = 4,
                             transpose: bool = False) -> jax.Array:
    """``T B`` (``T^T B`` with ``transpose``) for a lower-triangular ``T (C, C)`` and ``B (C, n)``,
    in row blocks of ``ceil(C / parts)`` rows of the result (``parts`` of them where that step
    divides C evenly enough, else fewer), each a product with only the columns of ``T`` (rows,
    transposed) where its block is not zero: about ``(parts + 1) / (2 parts)`` of one full
    product's FLOPs and of its reads of ``T``. The entries skipped are ``T``'s zeros, so it is the
    full product up to the rounding of sums in another order (tested). ``parts = 1``: one
    matmul."""
    c = lower.shape[0]
    if parts < 1:
        raise ValueError(f"parts must be >= 1, got {parts}")
    if parts == 1 or c < 2 * parts:
        return jnp.matmul(lower.T if transpose else lower, rhs, precision=precision)
    edges = _blocks(c, -(-c // parts))
    if transpose:  # row block [s, e) of T^T is T[s:, s:e]^T: T's rows from s on
        blocks = [jnp.matmul(lower[s:, s:e].T, rhs[s:], precision=precision) for s, e in edges]
    else:  # row block [s, e) of T is zero past column e
        blocks = [jnp.matmul(lower[s:e, :e], rhs[:e], precision=precision) for s, e in edges]
    return jnp.concatenate(blocks, axis=0)


def inverse_solve(inv, rhs, precision=HIGHEST, transpose: bool = False,
                  parts: int | None = None) -> jax.Array:
    """``L^-1 B`` (``L^-T B`` with ``transpose``) as a product with ``inv = L^-1``
    (:func:`lower_inverse`), ``B (C, n)`` or ``(C,)``. A matrix ``B`` is multiplied by
    :func:`lower_triangular_product` in ``parts`` row blocks (None: :func:`inverse_parts`, the
    backend's), skipping the inverse's zero blocks; a vector by one matrix-vector product."""
    if rhs.ndim == 1:
        parts = 1
    single = inverse_parts() if parts is None else parts
    batch = inverse_parts(batched=True) if parts is None else parts

    def product(t, b, n):
        return lower_triangular_product(t, b, precision, n, transpose)

    if single == batch:
        return product(inv, rhs, single)
    return split_by_batching(lambda t, b: product(t, b, single),
                             lambda t, b: product(t, b, batch))(inv, rhs)


def factor_solve(chol, rhs, precision=HIGHEST, method: str = "xla", transpose: bool = False,
                 inv=None) -> jax.Array:
    """:func:`lower_solve` against ``chol``, or the product with its inverse ``inv`` if given."""
    if inv is None:
        return lower_solve(chol, rhs, precision, method, transpose)
    return inverse_solve(inv, rhs, precision, transpose)


def blocked_cholesky(matrix, precision=HIGHEST, block: int | None = None) -> jax.Array:
    """Lower Cholesky factor of an SPD ``A (C, C)`` by blocked left-looking factorisation.

    Column block ``k`` (rows ``s:``) is ``A[s:, k] - L[s:, :s] L[k, :s]^T`` (one matmul at
    ``precision``); its top ``block x block`` square is factored by ``jnp.linalg.cholesky`` and
    the rows below are solved against that factor. ``A`` is taken to be symmetric. A
    matrix that is not positive definite gives non-finite entries from the failing block on, as
    ``jnp.linalg.cholesky`` does (:func:`kdpp_jax.regression.cholesky_with_jitter` tests that).
    """
    c = matrix.shape[0]
    cols = []  # (C - start, width) column blocks of L, rows start..C
    for start, stop in _blocks(c, block):
        panel = matrix[start:, start:stop]
        if cols:
            left = jnp.concatenate([col[start - s0:] for col, s0 in cols], axis=1)  # L[s:, :s]
            panel = panel - jnp.matmul(left, left[: stop - start].T, precision=precision)
        diag = jnp.linalg.cholesky(panel[: stop - start])
        below = panel[stop - start:]
        if below.shape[0]:
            below = solve_triangular(diag, below.T, lower=True).T
        cols.append((jnp.concatenate([diag, below], axis=0), start))
    # Assemble: block column k sits under start_k rows of zeros.
    return jnp.concatenate(
        [jnp.concatenate([jnp.zeros((s0, col.shape[1]), col.dtype), col], axis=0)
         if s0 else col for col, s0 in cols], axis=1)


def check_cholesky_form(method: str) -> str:
    """``method`` if it names a form of :func:`cholesky`, else ``ValueError``."""
    if method not in CHOLESKY_FORMS:
        raise ValueError(f"cholesky must be one of {CHOLESKY_FORMS}, got {method!r}")
    return method


#: the largest float64 order :func:`cholesky_in_place` factors by one LAPACK call on the CPU,
#: and the diagonal block of its blocked form above that
CPU_POTRF_MAX = 15360
CPU_POTRF_BLOCK = 8192


def cholesky_in_place(matrix, block: int | None = None) -> jax.Array:
    """Lower Cholesky factor of a symmetric positive definite matrix with as few copies of it as
    XLA allows.

    LAPACK and cuSOLVER take column-major matrices, and ``jnp.linalg.cholesky`` symmetrises its
    input first: a row-major N x N matrix gets a symmetrised copy and a transposed one. The
    factor here is that of ``matrix.T``, the same matrix read from its other triangle, whose
    column-major form is ``matrix``'s own row-major bytes, and nothing is symmetrised: XLA's CPU
    compiler then keeps one copy, for the factorisation that overwrites its operand (measured for
    the dual baselines' iterations, ``docs/performance.md``). For matrices symmetric entry by
    entry (those systems: the same products in the same order on both sides of the diagonal);
    for one symmetric only up to rounding it gives the factor of one of its triangles.

    On the CPU a float64 matrix above :data:`CPU_POTRF_MAX` rows (or any with ``block``) is
    factored by :func:`right_looking_cholesky` in diagonal blocks of :data:`CPU_POTRF_BLOCK`
    rows: the OpenBLAS 0.3.30 that jaxlib 0.10.2 calls through SciPy crashed (segmentation fault)
    in a two-thread ``dpotrf`` of order 16383 and of 16384 on a 2-core Intel Xeon (order 15360
    ran; with ``OPENBLAS_NUM_THREADS=1`` 16384 ran, in 38.9 s), and the dual baselines' blocks
    reach 16384 rows. The blocked form took 37.8 s at 16384 there, about twice what one call
    would (14.5 s for one call of order 14336, 29.6 s blocked in two): XLA's float64 matmuls on
    the CPU are slower than OpenBLAS's (README "Baselines")."""
    n = matrix.shape[0]
    if block is None and (jax.default_backend() == "cpu" and matrix.dtype == jnp.float64
                          and n > CPU_POTRF_MAX):
        block = CPU_POTRF_BLOCK
    if block is not None and n > block:
        return right_looking_cholesky(matrix, block)
    return jax.lax.linalg.cholesky(matrix.T, symmetrize_input=False)


def right_looking_cholesky(matrix, block: int, by_products: bool = False,
                           precision=HIGHEST) -> jax.Array:
    """Lower Cholesky factor of a symmetric positive definite ``A (N, N)`` from its lower
    triangle, by blocks of ``block`` columns updated in place: factor the diagonal block (one
    LAPACK call of at most ``block`` rows), solve the panel below it against that factor, and
    subtract the panel's products from the lower part of the trailing matrix one strip of
    ``block`` rows at a time, so no temporary is larger than ``block x N``. Float64 matmuls at
    full precision; the Python loops are unrolled (static slices, ``(N / block)^2 / 2`` strip
    updates). Unlike :func:`blocked_cholesky` (left-looking, its column blocks concatenated at
    the end) it keeps one N x N array: XLA's memory analysis of `arm10`'s DPP iteration without
    jittered tries on the CPU is 2.08 N^2 with it, 2.63 N^2 with :func:`blocked_cholesky`.
    ``by_products``: the form of :func:`right_looking_cholesky_by_products` (matmuls at
    ``precision``)."""
    n = matrix.shape[0]
    a = matrix
    for j in range(0, n, block):
        e = min(j + block, n)
        diag = jax.lax.linalg.cholesky(a[j:e, j:e], symmetrize_input=False)  # its lower triangle
        a = a.at[j:e, j:e].set(diag)
        if e == n:
            break
        if by_products:  # A_ij L_jj^-T as a product with the diagonal block's inverse
            d_inv = jax.lax.linalg.triangular_solve(diag, jnp.eye(e - j, dtype=a.dtype),
                                                    left_side=True, lower=True)
            panel = jnp.matmul(a[e:, j:e], d_inv.T, precision=precision)
        else:
            panel = jax.lax.linalg.triangular_solve(diag, a[e:, j:e], left_side=False,
                                                    lower=True, transpose_a=True)  # A_ij L_jj^-T
        a = a.at[e:, j:e].set(panel)
        if by_products:  # the whole trailing update in one matmul
            a = a.at[e:, e:].add(-jnp.matmul(panel, panel.T, precision=precision))
            continue
        for r in range(e, n, block):
            stop = min(r + block, n)
            update = jnp.matmul(panel[r - e:stop - e], panel[:stop - e].T, precision=precision)
            a = a.at[r:stop, e:stop].add(-update)
    return jnp.tril(a)


def right_looking_cholesky_by_products(matrix, block: int, precision=HIGHEST) -> jax.Array:
    """Lower Cholesky factor of a symmetric positive definite ``A (N, N)`` from its lower
    triangle, right-looking in blocks of ``block`` columns, with every FLOP but the diagonal
    blocks' in matmuls at ``precision``: factor the diagonal block (one ``block``-row call),
    invert it (one ``block x block`` triangular solve against the identity), form the panel
    below as ``A_ij L_jj^-T`` (a product, not a panel-wide solve) and subtract the panel's
    product with itself from the trailing matrix in one matmul. A candidate for the GPU (a
    batch of seeds' systems makes these batched matmuls, where a batched factorisation or panel
    solve is built for small matrices); ``scripts/bench_cholesky.py`` times it beside the other
    forms. The explicit diagonal inverses add rounding of the order of those blocks' condition
    numbers (the square roots of the matrix's at most); tested against numpy."""
    return right_looking_cholesky(matrix, block, by_products=True, precision=precision)


def cholesky(matrix, precision=HIGHEST, method: str = "xla") -> jax.Array:
    """Lower Cholesky factor of an SPD matrix in the form ``method`` names (module docstring), or
    ``"in_place"``: :func:`cholesky_in_place` (internal, for the dual baselines)."""
    if method == "in_place":
        return cholesky_in_place(matrix)
    if check_cholesky_form(method) == "xla":
        batch = check_cholesky_form(batch_form("cholesky", "xla"))
        if batch == "xla":
            return xla_cholesky(matrix)
        return split_by_batching(xla_cholesky, lambda m: cholesky(m, precision, batch))(matrix)
    if method == "right_looking":
        return right_looking_cholesky_by_products(matrix, SOLVE_BLOCK, precision)
    return blocked_cholesky(matrix, precision)


def xla_cholesky(matrix) -> jax.Array:
    """XLA's one Cholesky call on the lower triangle as it is: the learners' systems are
    symmetric up to rounding, and symmetrising first is one more C x C pass (0.13 ms of a
    4096-slot update on an H200)."""
    return jax.lax.linalg.cholesky(matrix, symmetrize_input=False)
