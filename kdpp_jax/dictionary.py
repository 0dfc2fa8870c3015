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
order (line 7); :func:`grow_dictionary` gives exactly the result of that sequential loop, but
rejects most samples in one batched pass and decides the rest in blocks.
"""

from __future__ import annotations

import functools
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import solve_triangular

from kdpp_jax.blocks import on_leading_block
from kdpp_jax.kernels import HIGHEST, KernelParams, product_gram
from kdpp_jax.linalg import inverse_solve, lower_solve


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


def leading_slots(d: Dictionary, k: int) -> Dictionary:
    """The dictionary's first ``k >= count`` slots: the same points, and the leading ``k x k``
    block of its factor is the factor of the leading block of ``K_MM`` (lower triangular), so
    every product over the dictionary is unchanged (the slots past ``count`` are padding)."""
    if k == d.capacity:
        return d
    return Dictionary(d.states[:k], d.actions[:k], d.chol[:k, :k], d.count)


class GrowthInfo(NamedTuple):
    added: jax.Array  # () int32 points added in this pass
    rejected_full: jax.Array  # () int32 novel points not added because the buffer was full
    candidates: jax.Array  # () int32 points that survived the batched pre-filter
    #: ``(C, B)`` ``P0 = L0^-1 k_M`` of every sample offered (padding samples too) against the
    #: dictionary at the start of the pass, zero in the rows past its count: their rows of the
    #: whitened features ``P``, which the kept ``P P^T`` adds (:meth:`kdpp_jax.learner.Learner.
    #: update_gram`), so the learner multiplies by the factor's inverse once for both
    projection: jax.Array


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


def ald_novelty(d: Dictionary, s, a, params: KernelParams, precision=HIGHEST,
                solve: str = "xla") -> jax.Array:
    """ALD novelty delta of Eq. 19 for a batch against the current dictionary, ``(B,)``.

    An empty dictionary gives k(x, x) = 1 for every point.
    """
    k = dictionary_kernel(d, s, a, params, precision)  # (B, C)
    proj = lower_solve(d.chol, k.T, precision, solve)  # (C, B) = L^-1 k_M
    return 1.0 - jnp.sum(proj * proj, axis=0)


#: candidates per block of :func:`grow_dictionary` (a power of two, for the GPU kernel)
GROWTH_BLOCK = 32
#: blocks per step of :func:`grow_dictionary`'s loop on a GPU. The loop's trip count depends on
#: the survivors, so XLA's GPU runtime copies its condition to the host and waits each step
#: (about 30 us on an H200, 48 such waits in a hand-size update); four blocks a step cut the
#: growth's waits to a quarter for at most three blocks of work on offers that are not there
#: (no point is ever taken from them): on an H100 the hand-size growth took 2.40 against 2.68 ms
#: from the host (docs/performance.md, 2026-12-21). On the CPU a step costs no wait, so one block
#: a step.
GPU_GROWTH_GROUP = 4


def block_ald(s, offered, scalars):
    """In-order ALD on one block of candidates, given their conditional kernel ``s`` (b x b).

    Candidate i (in order) is added when it is offered and either its conditional novelty
    ``s_ii`` (given every point added before it, the block's earlier ones included) exceeds TOL or
    the dictionary is still empty, and the buffer has room; an addition is one right-looking
    Cholesky step on ``s``. Written with masks and reductions only (no dynamic indexing), so the
    same function is the body of the GPU kernel (:func:`block_ald_pallas`) and plain XLA code.

    Args:
      s: ``(b, b)`` conditional kernel of the block's candidates.
      offered: ``(b,)`` 1.0 where the candidate is offered (valid, not pre-rejected), else 0.0.
      scalars: ``(max(b, 4),)``: ``[TOL, jitter, room (additions the buffer still takes), empty (1.0 if
        no point was added yet), 0, ...]``.
    Returns:
      ``lb`` (b x b lower): column i is the new Cholesky column of an added candidate i (diagonal:
      the jittered pivot ``sqrt(s_ii + jitter)``) and ``e_i`` otherwise; ``flags`` (b,): 1.0 added,
      2.0 novel but refused because the buffer is full, 0.0 rejected.
    """
    b = s.shape[0]
    idx = jax.lax.broadcasted_iota(jnp.int32, (b,), 0)
    cols = jax.lax.broadcasted_iota(jnp.int32, (b, b), 1)
    pick = lambda v, i: jnp.sum(jnp.where(idx == i, v, 0.0))  # noqa: E731  v[i]
    sidx = jax.lax.broadcasted_iota(jnp.int32, scalars.shape, 0)
    tol, jitter, room, empty0 = (jnp.sum(jnp.where(sidx == k, scalars, 0.0)) for k in range(4))

    # Selects only, no bool-to-float conversions: the Triton lowering mistypes those. Nor a
    # select between two Python scalars (``where(c, 1.0, 2.0)``): Pallas' Triton lowering of
    # select_n types weak-typed literal operands like the predicate, as booleans (jax 0.10), so
    # the flag 2.0 came out as 0.0 in float32 and float64 failed to compile; the flags are
    # selected between traced vectors instead.
    one = jnp.ones((b,), s.dtype)

    def step(i, carry):
        sw, lb, flags, added, empty = carry
        col = jnp.sum(jnp.where(cols == i, sw, 0.0), axis=1)  # sw[:, i]
        novelty = pick(col, i)
        novel = (pick(offered, i) > 0.5) & ((novelty > tol) | (empty > 0.5))
        take = novel & (added < room)
        pivot = jnp.sqrt(jnp.maximum(novelty + jitter, jitter))
        off = jnp.where((idx > i) & take, col / pivot, 0.0)
        new_col = off + jnp.where(idx == i, jnp.where(take, pivot, 1.0), 0.0)
        lb = jnp.where(cols == i, new_col[:, None], lb)
        sw = sw - off[:, None] * off[None, :]
        flag = jnp.where(take, one, jnp.where(novel, 2.0 * one, 0.0 * one))
        flags = jnp.where(idx == i, flag, flags)
        return sw, lb, flags, jnp.where(take, added + 1.0, added), jnp.where(take, 0.0, empty)

    zero = jnp.zeros((), s.dtype)
    init = (s, jnp.zeros_like(s), jnp.zeros((b,), s.dtype), zero, empty0)
    _, lb, flags, _, _ = jax.lax.fori_loop(0, b, step, init)
    return lb, flags


def block_ald_pallas(s, offered, scalars, interpret: bool = False, **pallas_call_kwargs):
    """:func:`block_ald` as one GPU kernel (Pallas): the block's b sequential steps run on chip
    instead of as b rounds of XLA kernels, each bound by launch latency. ``pallas_call_kwargs``
    go to ``pl.pallas_call`` (a test lowers it with Triton's compiler parameters and ``debug``)."""
    from jax.experimental import pallas as pl

    def kernel(s_ref, offered_ref, scalars_ref, lb_ref, flags_ref):
        lb, flags = block_ald(s_ref[...], offered_ref[...], scalars_ref[...])
        lb_ref[...] = lb
        flags_ref[...] = flags

    b = s.shape[0]
    out = (jax.ShapeDtypeStruct((b, b), s.dtype), jax.ShapeDtypeStruct((b,), s.dtype))
    return pl.pallas_call(kernel, out_shape=out, interpret=interpret,
                          **pallas_call_kwargs)(s, offered, scalars)


def pallas_probe_block(dtype, b: int = GROWTH_BLOCK):
    """A fixed block for :func:`pallas_agrees`: the Gram of 32 Gaussian points in 3-D, 80%
    offered, TOL = 1e-2, room for 16, so that some candidates are added, some rejected and some
    refused because the buffer is full (each of the three flags)."""
    rng = np.random.default_rng(0)
    x = rng.standard_normal((b, 3))
    s = jnp.asarray(np.exp(-0.5 * np.sum((x[:, None] - x[None]) ** 2, -1)), dtype)
    offered = jnp.asarray(rng.random(b) < 0.8, dtype)
    scalars = jnp.zeros((max(b, 4),), dtype).at[:4].set(
        jnp.asarray([1e-2, 1e-6, b // 2, 1.0], dtype))
    return s, offered, scalars


def run_concrete(f, *args):
    """``f(*args)`` as numpy arrays, on concrete ``args``, even when called inside a trace: the
    function is lowered and compiled ahead of time and the executable called directly, so nothing
    is staged into the enclosing program (the backend probes run this way)."""
    out = jax.jit(f).lower(*args).compile()(*args)
    return jax.tree_util.tree_map(np.asarray, out)


@functools.lru_cache(maxsize=None)
def pallas_agrees(dtype_name: str, interpret: bool = False) -> bool:
    """Whether :func:`block_ald_pallas` compiles, runs and agrees with :func:`block_ald` here
    (probed once per dtype on :func:`pallas_probe_block`); warns and returns False if not.

    The first call usually comes from inside a trace (``grow_dictionary`` under the learner's
    ``jit``/``vmap``), where every ``jnp`` operation would be staged and the comparison could not be
    read; the probe's inputs are built eagerly there and both forms run ahead-of-time compiled
    (:func:`run_concrete`), so it answers the same inside a trace as outside. The kernel is also
    probed under ``vmap`` (two blocks, the second with the offers reversed), as the learner runs
    it for many seeds at once."""
    try:
        with jax.ensure_compile_time_eval():
            s, offered, scalars = pallas_probe_block(dtype_name)
            two = (jnp.stack([s, s]), jnp.stack([offered, offered[::-1]]),
                   jnp.stack([scalars, scalars]))
        kernel = functools.partial(block_ald_pallas, interpret=interpret)
        tol = 1e-4 if jnp.dtype(dtype_name).itemsize < 8 else 1e-10
        agree = True
        for f, ref, args in ((kernel, block_ald, (s, offered, scalars)),
                             (jax.vmap(kernel), jax.vmap(block_ald), two)):
            lb, flags = run_concrete(f, *args)
            lb_ref, flags_ref = run_concrete(ref, *args)
            agree &= bool(np.all(flags == flags_ref)) and bool(np.allclose(lb, lb_ref, atol=tol))
        if not agree:
            warnings.warn("the Pallas growth kernel disagrees with the XLA form here; using the "
                          "XLA form", RuntimeWarning, stacklevel=3)
        return agree
    except Exception as e:  # noqa: BLE001 - any lowering failure means: use the XLA form
        first = (str(e).strip().splitlines() or [""])[0][:300]
        warnings.warn(f"the Pallas growth kernel does not run here for {dtype_name} "
                      f"({type(e).__name__}: {first}); using the XLA form (the same result)",
                      RuntimeWarning, stacklevel=3)
        return False


def _default_inner(dtype) -> str:
    if jax.default_backend() == "gpu" and pallas_agrees(jnp.dtype(dtype).name):
        return "pallas"
    return "xla"


def grow_dictionary(
    d: Dictionary,
    s: jax.Array,
    a: jax.Array,
    valid: jax.Array,
    params: KernelParams,
    tol,
    jitter=1e-6,
    precision=HIGHEST,
    block: int = GROWTH_BLOCK,
    inner: str | None = None,
    solve: str = "xla",
    block_sizes: tuple[int, ...] | None = None,
    inv: jax.Array | None = None,
    group: int | None = None,
) -> tuple[Dictionary, GrowthInfo]:
    """Algorithm 1 lines 7-15: offers samples to the dictionary in order.

    A sample is added when the dictionary is empty (line 8) or its novelty exceeds ``tol`` (line 13)
    and the buffer has room. When the buffer is full, novel samples are counted in
    ``GrowthInfo.rejected_full`` and nothing else changes.

    The result is exactly that of the sequential loop (tested against it), computed in blocks:

    1. Against the dictionary at the start of the pass, every candidate's projection
       ``P0 = L0^-1 k_M`` and novelty come from one batched triangular solve. Novelty only falls as
       the dictionary grows, so a candidate already at or below ``tol`` is rejected here; the
       survivors keep their order and go first.
    2. What remains is ALD on the survivors under the conditional kernel ``R = K_BB - P0^T P0``,
       an in-order incomplete Cholesky. Blocks of ``block`` survivors are taken in turn: the
       block's conditional kernel given every point added so far is one matmul, its sequential
       pass is :func:`block_ald` (one kernel on the GPU), and the added points' rows over all later
       candidates are one triangular solve.
    3. The added rows ``[P0^T, Lambda^T]`` are written into the global factor in one scatter.

    Args:
      d: the dictionary.
      s: ``(B, ds)`` sample states, in the order they were generated.
      a: ``(B, da)`` sample action codes.
      valid: ``(B,)`` bool, false for padding samples, which are never offered.
      params: kernel length scales.
      tol: the ALD threshold TOL.
      jitter: diagonal jitter of the Cholesky factor.
      block: survivors per block (static).
      inner: ``"pallas"`` (the default on GPU, if the kernel compiles there and agrees with the
        XLA form, :func:`pallas_agrees`; probed once) or
        ``"xla"`` (elsewhere) for the in-block pass; ``"interpret"`` runs the Pallas kernel in
        the interpreter (tests).
      solve: the form of the triangular solve against the factor (:mod:`kdpp_jax.linalg`).
      block_sizes: static sizes (increasing, the last the capacity) of the leading block of slots
        that step 1 runs on, the smallest holding the points at the start
        (:func:`kdpp_jax.blocks.on_leading_block`; exact, the slots past the count are padding
        and their rows of ``P0`` zero); None: the whole capacity.
      inv: ``L0^-1``, the inverse of ``d``'s factor, where the caller keeps it
        (``run.gram_inverse``, :func:`kdpp_jax.linalg.extend_lower_inverse`): step 1's solve is
        then a product with it (its leading square is the leading block's inverse), the same up
        to rounding (tested); None: the solve.
      group: blocks per step of the loop over blocks (static; the same result for any value,
        tested); None: :data:`GPU_GROWTH_GROUP` on a GPU, 1 elsewhere.
    Returns:
      The grown dictionary and a :class:`GrowthInfo`.
    """
    inner = _default_inner(d.chol.dtype) if inner is None else inner
    if inner not in ("pallas", "xla", "interpret"):
        raise ValueError(f"inner must be 'pallas', 'xla' or 'interpret', got {inner!r}")
    if block < 1 or block & (block - 1):
        raise ValueError(f"block must be a power of two, got {block}")
    if group is None:
        group = GPU_GROWTH_GROUP if jax.default_backend() == "gpu" else 1
    if group < 1:
        raise ValueError(f"group must be >= 1, got {group}")
    s, a, valid = jnp.asarray(s, d.states.dtype), jnp.asarray(a, d.actions.dtype), jnp.asarray(valid)
    dtype = d.chol.dtype
    b, c = s.shape[0], d.capacity
    count0 = d.count

    def projection_at(k):  # P0 on the first k slots, zero below
        dk = leading_slots(d, k)
        kernel = dictionary_kernel(dk, s, a, params, precision).T
        p = (lower_solve(dk.chol, kernel, precision, solve) if inv is None
             else inverse_solve(inv[:k, :k], kernel, precision))
        return jnp.pad(p, ((0, c - k), (0, 0)))

    sizes = (c,) if block_sizes is None else tuple(block_sizes)
    if sizes[-1] != c:
        raise ValueError(f"block_sizes {sizes} must end at the capacity {c}")
    p0 = on_leading_block(projection_at, count0, sizes)  # (C, B), zero rows past count0
    novelty0 = 1.0 - jnp.sum(p0 * p0, axis=0)
    survive = valid & ((novelty0 > tol) | (count0 == 0))
    # survivors first, in order; padded to whole groups of blocks with candidates that are never
    # offered
    nb = -(-b // (block * group)) * group
    bp = nb * block
    perm = jnp.argsort(~survive, stable=True).astype(jnp.int32)
    perm = jnp.concatenate([perm, jnp.full((bp - b,), b, jnp.int32)])  # b: a padding slot
    real = perm < b
    pc = jnp.take(p0, perm, axis=1, mode="fill", fill_value=0.0)  # (C, Bp)
    sc = jnp.take(s, perm, axis=0, mode="fill", fill_value=0.0)
    ac = jnp.take(a, perm, axis=0, mode="fill", fill_value=0.0)
    offered = jnp.take(survive, perm, mode="fill", fill_value=False)
    kbb = jnp.where(real[:, None] & real[None, :], product_gram(sc, ac, sc, ac, params, precision),
                    0.0)
    residual = kbb - jnp.matmul(pc.T, pc, precision=precision)  # conditional kernel R (Bp, Bp)
    survivors = jnp.sum(survive).astype(jnp.int32)
    pallas = inner in ("pallas", "interpret")

    def body(carry):
        k, lam, order, n, full = carry
        start = k * block
        lam_b = jax.lax.dynamic_slice_in_dim(lam, start, block, axis=1)  # (Bp, b)
        t = jax.lax.dynamic_slice_in_dim(residual, start, block, axis=0) - jnp.matmul(
            lam_b.T, lam, precision=precision)  # (b, Bp): conditional covariances of the block
        sblk = jax.lax.dynamic_slice_in_dim(t, start, block, axis=1)
        off = jax.lax.dynamic_slice_in_dim(offered, start, block).astype(dtype)
        room = (c - count0 - n).astype(dtype)
        empty = jnp.where(count0 + n == 0, 1.0, 0.0).astype(dtype)
        scalars = jnp.zeros((max(block, 4),), dtype).at[:4].set(
            jnp.stack([jnp.asarray(tol, dtype), jnp.asarray(jitter, dtype), room, empty]))
        if pallas:
            lb, flags = block_ald_pallas(sblk, off, scalars, interpret=inner == "interpret")
        else:
            lb, flags = block_ald(sblk, off, scalars)
        took = flags == 1.0
        rows = solve_triangular(lb, t, lower=True)  # (b, Bp): the added points' rows
        cols = start + jnp.arange(block, dtype=jnp.int32)
        rows = jnp.where(jnp.arange(bp)[None, :] == cols[:, None], jnp.diag(lb)[:, None], rows)
        rows = jnp.where(took[:, None], rows, 0.0)
        pos = jnp.where(took, n + jnp.cumsum(took).astype(jnp.int32) - 1, bp)  # out of range: dropped
        lam = lam.at[pos].set(rows, mode="drop")
        order = order.at[pos].set(cols, mode="drop")
        added = jnp.sum(took).astype(jnp.int32)
        return k + 1, lam, order, n + added, full + jnp.sum(flags == 2.0).astype(jnp.int32)

    init = (jnp.zeros((), jnp.int32), jnp.zeros((bp, bp), dtype), jnp.zeros((bp,), jnp.int32),
            jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))

    def step(carry):  # ``group`` blocks; those past the survivors offer nothing
        return jax.lax.fori_loop(0, group, lambda _, cr: body(cr), carry) if group > 1 else \
            body(carry)

    _, lam, order, added, rejected_full = jax.lax.while_loop(
        lambda carry: carry[0] * block < survivors, step, init)

    # Rows count0 + m (m < added) of the grown factor: [P0[:, order[m]]^T | lam[:m+1, order[m]]].
    m = jnp.arange(bp)
    new_part = jnp.where(m[None, :] <= m[:, None], lam[:, order].T, 0.0)  # (Bp, Bp) lower
    rows = pc[:, order].T  # (Bp, C), zero past count0
    cols = count0 + m  # column of each new point
    rows = rows.at[m[:, None], cols[None, :]].add(new_part, mode="drop")
    targets = jnp.where(m < added, count0 + m, c)  # out of range: dropped
    src = perm[order]
    new = Dictionary(
        states=d.states.at[targets].set(jnp.take(s, src, axis=0, mode="clip"), mode="drop"),
        actions=d.actions.at[targets].set(jnp.take(a, src, axis=0, mode="clip"), mode="drop"),
        chol=d.chol.at[targets].set(rows, mode="drop"),
        count=count0 + added,
    )
    return new, GrowthInfo(added, rejected_full, jnp.sum(valid & (novelty0 > tol)).astype(jnp.int32),
                           p0)
