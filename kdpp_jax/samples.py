"""The sample store: every transition gathered so far, in a fixed-capacity buffer (sample reuse).

Algorithm 1 line 16 regresses on the samples of all iterations l = 0..t, so the store holds
``capacity >= T * I * J`` transitions with an int32 count; rows at and past ``count`` are padding.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from kdpp_jax.rollout import Transitions


class SampleStore(NamedTuple):
    obs: jax.Array  # (N, ds)
    action: jax.Array  # (N,) int32
    reward: jax.Array  # (N,)
    next_obs: jax.Array  # (N, ds)
    count: jax.Array  # () int32

    @property
    def capacity(self) -> int:
        return self.obs.shape[0]

    @property
    def mask(self) -> jax.Array:
        return jnp.arange(self.capacity) < self.count


def empty_store(capacity: int, state_dim: int, dtype=jnp.float32) -> SampleStore:
    return SampleStore(
        obs=jnp.zeros((capacity, state_dim), dtype),
        action=jnp.zeros((capacity,), jnp.int32),
        reward=jnp.zeros((capacity,), dtype),
        next_obs=jnp.zeros((capacity, state_dim), dtype),
        count=jnp.zeros((), jnp.int32),
    )


def leading_samples(store: SampleStore, k: int) -> SampleStore:
    """The first ``k`` rows of the store (``k`` static): every stored sample where ``count <= k``,
    with the same count. A computation over the stored samples gives the same result on it as on
    the whole store, at the block's size (``baselines.dpp_linear.fit_on_leading_block``)."""
    return SampleStore(store.obs[:k], store.action[:k], store.reward[:k], store.next_obs[:k],
                       store.count)


def append_samples(store: SampleStore, batch: Transitions) -> tuple[SampleStore, jax.Array]:
    """Appends a flat batch ``(B, ...)`` of transitions at ``count``.

    If the batch does not fit, the store is returned unchanged and the second output (the number of
    transitions that could not be stored) is ``B``: nothing is overwritten or half-written.
    """
    b = batch.obs.shape[0]
    fits = store.count + b <= store.capacity
    start = jnp.where(fits, store.count, 0)

    def put(buf, new):
        updated = jax.lax.dynamic_update_slice_in_dim(buf, new.astype(buf.dtype), start, axis=0)
        return jnp.where(fits, updated, buf)

    new = SampleStore(
        obs=put(store.obs, batch.obs),
        action=put(store.action, batch.action),
        reward=put(store.reward, batch.reward),
        next_obs=put(store.next_obs, batch.next_obs),
        count=store.count + jnp.where(fits, b, 0).astype(jnp.int32),
    )
    return new, jnp.where(fits, 0, b).astype(jnp.int32)


def store_chunk(store: SampleStore, i, chunk_size: int):
    """Rows ``[i * chunk, (i + 1) * chunk)`` of the store: ``(obs, action, reward, next_obs,
    valid)``, each with leading dimension ``chunk_size``; ``valid`` marks stored rows."""

    def sl(x):
        return jax.lax.dynamic_slice_in_dim(x, i * chunk_size, chunk_size, axis=0)

    valid = i * chunk_size + jnp.arange(chunk_size) < store.count
    return sl(store.obs), sl(store.action), sl(store.reward), sl(store.next_obs), valid


def filled_chunks(store: SampleStore, chunk_size: int) -> jax.Array:
    """Number of chunks that hold samples, ``ceil(count / chunk)``; checks the capacity."""
    if store.capacity % chunk_size:
        raise ValueError(f"store capacity {store.capacity} is not a multiple of chunk {chunk_size}")
    return (store.count + chunk_size - 1) // chunk_size


def next_state_piece(rows: int, steps_per_trajectory: int) -> int:
    """How many rows of ``rows`` consecutive stored samples can need their next state evaluated
    (:func:`next_state_values`): at most ``ceil(rows / J)`` trajectory ends and the last row,
    rounded up to a multiple of 8, at most ``rows``."""
    need = -(-rows // steps_per_trajectory) + 1
    return min(rows, -(-need // 8) * 8)


def next_state_values(obs, next_obs, valid, values_s, evaluate, piece: int | None) -> jax.Array:
    """``f(s'_n)`` for rows ``n`` of consecutive stored samples, from ``values_s = f(s_n)``
    (``(R, ...)``), with ``evaluate: states (piece, ds) -> f (piece, ...)``. ``piece`` None:
    ``evaluate(next_obs)`` on every row, directly (``values_s`` unused, invalid rows as it gives).

    The rollouts append trajectory by trajectory, so a sample's next state is bit for bit the next
    row's state at every step of a trajectory but its last: there ``f(s'_n)`` is ``values_s``'s
    next row. Only the rest (the trajectory ends and the last row, :func:`next_state_piece` of
    them for ``R`` rows of J-step trajectories) are evaluated, gathered to the front, ``piece`` at
    a time in a while loop: exact in any layout (a store without that order has every row
    evaluated, just more slowly). Rows not ``valid`` are 0."""
    if piece is None:
        return evaluate(next_obs)
    rows = obs.shape[0]
    same = jnp.all(next_obs[:-1] == obs[1:], axis=1) & valid[:-1] & valid[1:]
    follows = jnp.concatenate([same, jnp.zeros((1,), bool)])
    shifted = jnp.concatenate([values_s[1:], jnp.zeros_like(values_s[:1])])
    out = jnp.where(follows.reshape((-1,) + (1,) * (values_s.ndim - 1)), shifted, 0.0)
    rest = valid & ~follows
    # the rows to evaluate first (a permutation), padded to whole pieces
    order = jnp.pad(jnp.argsort(~rest, stable=True), (0, -rows % piece))
    num_rest = jnp.sum(rest, dtype=jnp.int32)

    def body(carry):
        i, out = carry
        idx = jax.lax.dynamic_slice_in_dim(order, i * piece, piece)
        live = i * piece + jnp.arange(piece) < num_rest
        vals = evaluate(next_obs[idx])
        # rows past the rest are written nowhere (an index out of range, dropped)
        return i + 1, out.at[jnp.where(live, idx, rows)].set(vals, mode="drop")

    _, out = jax.lax.while_loop(lambda c: c[0] * piece < num_rest, body,
                                (jnp.zeros((), jnp.int32), out))
    return out
