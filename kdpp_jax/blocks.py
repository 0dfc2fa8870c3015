"""Static leading blocks of padded buffers: a computation over a buffer that fills from slot 0
runs on the smallest of a few static sizes that holds what is stored, picked at run time by
``jax.lax.switch`` (shapes stay static, XLA compiles one branch per size).

Used for the N x N dual solves of DPP and LSPI (the sample store), KLSPI's fit and KDPP's
regression (the dictionary). Exact where the padding decouples: identity rows and columns with
zero right-hand sides, or dictionary slots past the count (zero kernel columns, identity factor).
A switch whose index is batched (``vmap``) runs every branch, so under a ``vmap`` over
independent learners named :data:`SEED_AXIS` (as :func:`kdpp_jax.train.seed_batched` names it)
the size is the one that holds the largest count of the batch (``lax.pmax``, unbatched): one
branch runs, vmapped, for every member. Under a ``vmap`` without that name the whole capacity
is used.
"""

from __future__ import annotations

import functools
import math
from typing import Callable

import jax
import jax.numpy as jnp

try:  # to tell a batched size index (vmap without SEED_AXIS) from an unbatched one
    from jax._src.interpreters.batching import BatchTracer as _BatchTracer
except ImportError:  # pragma: no cover - a jax without it: indices are taken as unbatched
    _BatchTracer = ()

#: the ``vmap`` axis name of a batch of independent learners (seeds, hyperparameter settings)
SEED_AXIS = "seeds"

#: dictionaries below this capacity keep one size: their whole capacity costs little, and every
#: size is one more compiled branch (the learners' :func:`dictionary_block_sizes`)
MIN_BLOCKED_CAPACITY = 1024


def leading_block_sizes(capacity: int, unit: int, num_sizes: int) -> tuple[int, ...]:
    """Static sizes ``k_1 < ... < k_B = capacity`` (multiples of ``unit``: whole chunks of the
    store, say) of the leading block that a solve runs on, about ``capacity / num_sizes`` apart;
    ``num_sizes = 1`` gives ``(capacity,)``.

    The store fills from row 0, so with T iterations of equal batches iteration t needs only the
    leading ``t / T`` of the capacity; O(N^3) solves over those blocks cost about
    ``(1 / B) sum_j (j / B)^3`` of the full ones over a run (0.32 for B = 8 sizes, 1/4 as B
    grows)."""
    if capacity % unit:
        raise ValueError(f"capacity {capacity} is not a multiple of {unit}")
    if num_sizes < 1:
        raise ValueError(f"num_sizes must be >= 1, got {num_sizes}")
    units = capacity // unit
    steps = {-(-units * j // num_sizes) for j in range(1, num_sizes + 1)}
    return tuple(sorted(unit * max(1, s) for s in steps))


def dictionary_block_sizes(capacity: int, num_sizes: int) -> tuple[int, ...]:
    """The leading-block sizes of a dictionary of ``capacity`` slots (KDPP's regression and
    novelty pass, KLSPI's fit): multiples of gcd(capacity, 32), ``num_sizes`` of them, or the
    whole capacity alone below :data:`MIN_BLOCKED_CAPACITY`."""
    if capacity < MIN_BLOCKED_CAPACITY:
        return (capacity,)
    return leading_block_sizes(capacity, math.gcd(capacity, 32), num_sizes)


def batch_max(x, axis_name: str = SEED_AXIS):
    """``x``'s largest value over the ``vmap`` axis ``axis_name``, one unbatched value for the
    whole batch; ``x`` itself where no such axis is bound (a single learner, or ``lax.map``)."""
    try:
        return jax.lax.pmax(x, axis_name)
    except NameError:  # the axis is not bound here
        return x


def on_leading_block(run_at: Callable, count, sizes: tuple[int, ...], axis_name: str = SEED_AXIS):
    """``run_at(k)`` for the smallest ``k`` in ``sizes`` with ``k >= count``.

    ``jax.lax.switch`` over the static sizes, one branch run: for one learner, for seeds under
    ``lax.map``, and under a ``vmap`` named ``axis_name``, where the size holds the largest
    count of the batch (:func:`batch_max`). A ``count`` batched over another axis would make the
    switch run every size, so there the last size is used. Every branch must return the same
    shapes."""
    if not sizes or list(sizes) != sorted(set(sizes)):
        raise ValueError(f"sizes {sizes} must increase strictly")
    if len(sizes) == 1:
        return run_at(sizes[0])
    count = batch_max(count, axis_name)
    if isinstance(count, _BatchTracer):
        return run_at(sizes[-1])
    index = jnp.searchsorted(jnp.asarray(sizes, jnp.int32), count.astype(jnp.int32), side="left")
    return jax.lax.switch(jnp.minimum(index, len(sizes) - 1),
                          [functools.partial(run_at, k) for k in sizes])
