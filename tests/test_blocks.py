"""kdpp_jax.blocks: which leading block runs for one learner, seeds under lax.map, seeds vmapped
with the seed axis (one block for the batch: the one that holds its largest count) and without
it (the whole capacity), told by the branches that actually ran."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kdpp_jax.blocks import (
    MIN_BLOCKED_CAPACITY,
    SEED_AXIS,
    batch_max,
    dictionary_block_sizes,
    on_leading_block,
)

SIZES = (4, 8, 12, 16)


def traced_sum(ran):
    """``run_at(k)``: the sum of the first k entries, recording k whenever the branch runs."""
    def run_at(k):
        def fn(x):
            jax.debug.callback(lambda: ran.append(k))
            return jnp.sum(x[:k])
        return fn

    return lambda x, count: on_leading_block(lambda k: run_at(k)(x), count, SIZES)


@pytest.mark.parametrize("how", ["single", "map", "vmap_seed_axis", "vmap_unnamed"])
def test_the_branches_that_run(how):
    x = jnp.arange(1.0, 33.0).reshape(2, 16)
    counts = jnp.asarray([3, 6], jnp.int32)  # blocks 4 and 8 on their own
    ran = []
    f = traced_sum(ran)
    if how == "single":
        got = [jax.jit(f)(x[i], counts[i]) for i in range(2)]
        want_ran, want = {4, 8}, [jnp.sum(x[0, :4]), jnp.sum(x[1, :8])]
    elif how == "map":
        got = jax.jit(lambda x, c: jax.lax.map(lambda a: f(*a), (x, c)))(x, counts)
        want_ran, want = {4, 8}, [jnp.sum(x[0, :4]), jnp.sum(x[1, :8])]
    elif how == "vmap_seed_axis":  # one block for both: the one holding the largest count
        got = jax.jit(jax.vmap(f, axis_name=SEED_AXIS))(x, counts)
        want_ran, want = {8}, [jnp.sum(x[0, :8]), jnp.sum(x[1, :8])]
    else:  # a vmap without the seed axis: every branch would run, so the whole capacity does
        got = jax.jit(jax.vmap(f))(x, counts)
        want_ran, want = {16}, [jnp.sum(x[0]), jnp.sum(x[1])]
    jax.effects_barrier()
    assert set(ran) == want_ran, ran
    np.testing.assert_allclose(np.asarray(got), np.asarray(want))


def test_batch_max_is_the_batch_max_under_the_seed_axis_and_the_value_elsewhere():
    v = jnp.asarray([3, 9, 5], jnp.int32)
    out = jax.vmap(lambda c: batch_max(c) + 0 * c, axis_name=SEED_AXIS)(v)
    np.testing.assert_array_equal(out, [9, 9, 9])
    assert int(batch_max(jnp.int32(4))) == 4
    np.testing.assert_array_equal(jax.vmap(batch_max)(v), v)  # another axis: each its own


def test_sizes_must_increase():
    with pytest.raises(ValueError, match="increase strictly"):
        on_leading_block(lambda k: k, jnp.int32(1), (8, 4))


def test_dictionary_block_sizes():
    assert dictionary_block_sizes(256, 8) == (256,)  # below MIN_BLOCKED_CAPACITY: one size
    assert dictionary_block_sizes(4096, 8) == tuple(512 * j for j in range(1, 9))
    assert dictionary_block_sizes(6144, 8)[0] == 768 and dictionary_block_sizes(6144, 1) == (6144,)
    assert dictionary_block_sizes(MIN_BLOCKED_CAPACITY, 4) == (256, 512, 768, 1024)
