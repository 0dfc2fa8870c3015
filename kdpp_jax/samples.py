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
