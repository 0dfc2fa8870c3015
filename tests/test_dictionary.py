import functools
import re

import jax
import jax.numpy as jnp
import pytest
import numpy as np
from conftest import jit_grow, np_product_gram

from kdpp_jax.dictionary import ald_novelty, empty_dictionary, grow_dictionary
from kdpp_jax.kernels import KernelParams

PARAMS = KernelParams(1.5, 3.0)


def np_grow(s, a, tol, jitter, capacity, ls=(1.5, 3.0)):
    """Float64 reference of Algorithm 1 lines 7-15: sequential ALD with explicit solves."""
    chosen = []
    rejected_full = 0
    for i in range(len(s)):
        if not chosen:
            chosen.append(i)
            continue
        ds, da = s[chosen], a[chosen]
        kmm = np_product_gram(ds, da, ds, da, *ls) + jitter * np.eye(len(chosen))
        k = np_product_gram(ds, da, s[i : i + 1], a[i : i + 1], *ls)[:, 0]
        delta = 1.0 - k @ np.linalg.solve(kmm, k)
        if delta > tol:
            if len(chosen) < capacity:
                chosen.append(i)
            else:
                rejected_full += 1
    return chosen, rejected_full


def candidates(rng, n=150):
    s = rng.uniform(-0.8, 0.8, size=(n, 3))
    a = rng.integers(-1, 2, size=(n, 2)).astype(float)
    return s, a


# every form jitted, as the learner runs it; two also eagerly, as a caller outside jit runs it
# (the Python around the lax loops on concrete arrays; eager dispatch took 6-10 s a form on 2
# cores, the jitted forms under 3 s)
GROWTH_FORMS = [(32, "xla", 1), (4, "xla", 1), (8, "interpret", 1), (4, "xla", 4), (8, "xla", 3),
                (32, "xla", 4)]


@pytest.mark.parametrize("jitted, block, inner, group",
                         [(True, *f) for f in GROWTH_FORMS]
                         + [(False, 4, "xla", 1), (False, 8, "interpret", 1)],
                         ids=lambda v: {True: "jit", False: "nojit"}.get(v) if isinstance(v, bool)
                         else None)
def test_growth_matches_sequential_reference(x64, rng, jitted, block, inner, group):
    """Exact in-order ALD whatever the block size and the blocks per loop step (``group``: the
    steps past the survivors run on offers that are not there); ``interpret`` runs the GPU
    kernel's code."""
    s, a = candidates(rng)
    want, _ = np_grow(s, a, 1e-3, 1e-8, 1000)
    assert 20 < len(want) < len(s)  # a non-trivial selection
    d = empty_dictionary(200, 3, 2, jnp.float64)
    grow = functools.partial(grow_dictionary, block=block, inner=inner, group=group)
    grow = jax.jit(grow) if jitted else grow
    d, info = grow(d, s, a, jnp.ones(len(s), bool), PARAMS, 1e-3, 1e-8)
    assert int(d.count) == len(want) == int(info.added)
    np.testing.assert_allclose(d.states[: len(want)], s[want])
    np.testing.assert_allclose(d.actions[: len(want)], a[want])
    # the incremental factor is the Cholesky factor of K_MM + jitter I, identity on padding
    m = len(want)
    kmm = np_product_gram(s[want], a[want], s[want], a[want], 1.5, 3.0) + 1e-8 * np.eye(m)
    np.testing.assert_allclose(d.chol[:m, :m], np.linalg.cholesky(kmm), atol=1e-9)
    np.testing.assert_allclose(d.chol[m:, m:], np.eye(200 - m))
    np.testing.assert_allclose(d.chol[m:, :m], 0.0)


def test_growth_in_two_batches_equals_one(x64, rng):
    s, a = candidates(rng)
    one, _ = jit_grow(empty_dictionary(200, 3, 2, jnp.float64), s, a,
                      jnp.ones(len(s), bool), PARAMS, 1e-3, 1e-8)
    two = empty_dictionary(200, 3, 2, jnp.float64)
    for part in (slice(0, 50), slice(50, None)):
        two, _ = jit_grow(two, s[part], a[part], jnp.ones(len(s[part]), bool), PARAMS, 1e-3, 1e-8)
    assert int(one.count) == int(two.count)
    np.testing.assert_allclose(one.chol, two.chol, atol=1e-12)


def test_growth_prefilter_on_the_leading_block_equals_the_whole_capacity(x64, rng):
    """Step 1 of the growth on the smallest leading block holding the points: the same points
    and factor as over the whole capacity, in batches that start empty (count 0), at a block's
    size exactly and between sizes; also with step 1's solve as a product with the factor's
    inverse, kept across the batches as the learner keeps it (``run.gram_inverse``)."""
    from kdpp_jax.linalg import extend_lower_inverse

    s, a = candidates(rng, 200)
    sizes = (16, 30, 48, 64, 128, 200)  # starts 0, 30 (a size exactly), 56, 68 here
    whole = blocks = kept = empty_dictionary(200, 3, 2, jnp.float64)
    inv = jnp.eye(200)
    grow = jax.jit(grow_dictionary, static_argnames=("block_sizes",))
    starts = []
    # batches of one size: each form of the growth compiles once
    for part in (slice(0, 30), slice(30, 60), slice(60, 90), slice(90, 120)):
        ok = jnp.ones(len(s[part]), bool)
        starts.append(int(blocks.count))
        whole, _ = grow(whole, s[part], a[part], ok, PARAMS, 1e-3, 1e-8)
        blocks, info = grow(blocks, s[part], a[part], ok, PARAMS, 1e-3, 1e-8, block_sizes=sizes)
        assert int(blocks.count) == int(whole.count)
        np.testing.assert_allclose(blocks.chol, whole.chol, rtol=0, atol=1e-13)
        np.testing.assert_allclose(blocks.states, whole.states, rtol=0, atol=0)
        grown, _ = grow(kept, s[part], a[part], ok, PARAMS, 1e-3, 1e-8, block_sizes=sizes,
                        inv=inv)
        assert int(grown.count) == int(whole.count)
        np.testing.assert_allclose(grown.chol, whole.chol, rtol=0, atol=1e-12)
        np.testing.assert_allclose(grown.states, whole.states, rtol=0, atol=0)
        inv = extend_lower_inverse(inv, grown.chol, kept.count, grown.count, 16)
        kept = grown
    assert starts[0] == 0 and len({min(k for k in sizes if k >= c) for c in starts}) >= 3, starts
    with pytest.raises(ValueError, match="end at the capacity"):
        grow_dictionary(whole, s[:5], a[:5], jnp.ones(5, bool), PARAMS, 1e-3, block_sizes=(16, 64))


def test_novelty_matches_eq19(x64, rng, maybe_jit):
    s, a = candidates(rng, 40)
    d, _ = jit_grow(empty_dictionary(64, 3, 2, jnp.float64), s[:20], a[:20],
                    jnp.ones(20, bool), PARAMS, 1e-2, 1e-8)
    m = int(d.count)
    ds, da = np.asarray(d.states[:m]), np.asarray(d.actions[:m])
    kmm = np_product_gram(ds, da, ds, da, 1.5, 3.0) + 1e-8 * np.eye(m)
    k = np_product_gram(ds, da, s[20:], a[20:], 1.5, 3.0)
    want = 1.0 - np.einsum("mi,mi->i", k, np.linalg.solve(kmm, k))
    got = maybe_jit(ald_novelty)(d, s[20:], a[20:], PARAMS)
    np.testing.assert_allclose(got, want, atol=1e-10)
    assert bool(jnp.all(got >= -1e-10)) and bool(jnp.all(got <= 1.0))


def test_empty_dictionary_novelty_is_one():
    d = empty_dictionary(8, 2, 1)
    np.testing.assert_allclose(ald_novelty(d, jnp.ones((3, 2)), jnp.zeros((3, 1)), PARAMS), 1.0)


def test_capacity_does_not_change_result(x64, rng):
    s, a = candidates(rng)
    small, _ = jit_grow(empty_dictionary(100, 3, 2, jnp.float64), s, a,
                        jnp.ones(len(s), bool), PARAMS, 1e-3, 1e-8)
    big, _ = jit_grow(empty_dictionary(300, 3, 2, jnp.float64), s, a,
                      jnp.ones(len(s), bool), PARAMS, 1e-3, 1e-8)
    m = int(small.count)
    assert m == int(big.count) < 100
    np.testing.assert_allclose(small.chol[:m, :m], big.chol[:m, :m], atol=1e-13)
    np.testing.assert_allclose(small.states[:m], big.states[:m])


@pytest.mark.parametrize("group", [1, 4])
def test_full_buffer_stops_adding_and_counts(x64, rng, group):
    s, a = candidates(rng)
    want, want_rejected = np_grow(s, a, 1e-3, 1e-8, capacity=10)
    grow = jax.jit(functools.partial(grow_dictionary, block=8, group=group))
    d, info = grow(empty_dictionary(10, 3, 2, jnp.float64), s, a, jnp.ones(len(s), bool), PARAMS,
                   1e-3, 1e-8)
    assert int(d.count) == 10 and int(info.rejected_full) == want_rejected > 0
    np.testing.assert_allclose(d.states, s[want])
    kmm = np_product_gram(s[want], a[want], s[want], a[want], 1.5, 3.0) + 1e-8 * np.eye(10)
    np.testing.assert_allclose(d.chol, np.linalg.cholesky(kmm), atol=1e-9)


def test_buffer_filling_in_a_later_batch(x64, rng):
    s, a = candidates(rng)
    want, want_rejected = np_grow(s, a, 1e-3, 1e-8, capacity=30)
    d = empty_dictionary(30, 3, 2, jnp.float64)
    rejected = 0
    for part in (slice(0, 40), slice(40, None)):
        d, info = jit_grow(d, s[part], a[part], jnp.ones(len(s[part]), bool), PARAMS, 1e-3, 1e-8)
        rejected += int(info.rejected_full)
    assert int(d.count) == 30 and rejected == want_rejected
    np.testing.assert_allclose(d.states, s[want])
    kmm = np_product_gram(s[want], a[want], s[want], a[want], 1.5, 3.0) + 1e-8 * np.eye(30)
    np.testing.assert_allclose(d.chol, np.linalg.cholesky(kmm), atol=1e-9)


def test_invalid_samples_are_never_offered(x64, rng):
    s, a = candidates(rng, 30)
    valid = np.arange(30) % 2 == 0
    d, _ = jit_grow(empty_dictionary(64, 3, 2, jnp.float64), s, a, valid, PARAMS, 1e-3, 1e-8)
    want, _ = np_grow(s[valid], a[valid], 1e-3, 1e-8, 64)
    np.testing.assert_allclose(d.states[: int(d.count)], s[valid][want])


def test_growth_rejects_bad_block_and_inner(x64, rng):
    s, a = candidates(rng, 10)
    d = empty_dictionary(20, 3, 2, jnp.float64)
    with pytest.raises(ValueError, match="power of two"):
        grow_dictionary(d, s, a, jnp.ones(10, bool), PARAMS, 1e-3, block=6)
    with pytest.raises(ValueError, match="inner"):
        grow_dictionary(d, s, a, jnp.ones(10, bool), PARAMS, 1e-3, inner="cuda")
    with pytest.raises(ValueError, match="group"):
        grow_dictionary(d, s, a, jnp.ones(10, bool), PARAMS, 1e-3, group=0)


def test_growth_block_kernel_matches_xla(x64, rng):
    """The Pallas kernel (interpreted on the CPU) and the XLA form of one block agree, with the
    buffer's room running out inside the block."""
    from kdpp_jax.dictionary import block_ald, block_ald_pallas

    x = rng.normal(size=(8, 5))
    sblk = np.exp(-0.5 * ((x[:, None] - x[None]) ** 2).sum(-1))
    offered = np.array([1, 1, 0, 1, 1, 1, 1, 1], float)
    scalars = np.array([1e-3, 1e-8, 3, 0, 0, 0, 0, 0], float)
    lb, flags = block_ald(jnp.asarray(sblk), jnp.asarray(offered), jnp.asarray(scalars))
    lb2, flags2 = block_ald_pallas(jnp.asarray(sblk), jnp.asarray(offered), jnp.asarray(scalars),
                                   interpret=True)
    np.testing.assert_allclose(lb2, lb, rtol=1e-12, atol=1e-14)
    np.testing.assert_array_equal(flags2, flags)
    np.testing.assert_array_equal(np.asarray(flags) == 1, [1, 1, 0, 1, 0, 0, 0, 0])
    assert np.all(np.asarray(flags)[4:] == 2)  # novel, refused: the room of 3 is used
    # the added columns are the Cholesky factor of the added candidates' kernel (+ jitter)
    took = [0, 1, 3]
    np.testing.assert_allclose(np.asarray(lb)[np.ix_(took, took)],
                               np.linalg.cholesky(sblk[np.ix_(took, took)] + 1e-8 * np.eye(3)),
                               atol=1e-12)


def test_pallas_probe_answers_inside_a_trace(x64):
    """The probe's first call comes from grow_dictionary under the learner's jit: there it must
    still run and compare concrete values (it once failed there and always chose the XLA form)."""
    import kdpp_jax.dictionary as dictionary

    dictionary.pallas_agrees.cache_clear()
    seen = []

    @jax.jit
    def traced(x):
        seen.append(dictionary.pallas_agrees("float64", interpret=True))
        return x

    traced(1.0)
    assert seen == [True]
    dictionary.pallas_agrees.cache_clear()


def test_pallas_probe_checks_agreement(x64, monkeypatch):
    """The probe that makes the Pallas kernel the GPU default: its block adds some candidates and
    rejects and refuses others (all three flags), the interpreted kernel passes it, and a kernel
    that disagrees is refused."""
    import kdpp_jax.dictionary as dictionary

    dictionary.pallas_agrees.cache_clear()
    _, flags = dictionary.block_ald(*dictionary.pallas_probe_block(jnp.float64))
    assert set(np.asarray(flags).tolist()) == {0.0, 1.0, 2.0}
    assert dictionary.pallas_agrees("float64", interpret=True)
    real = dictionary.block_ald_pallas

    def wrong(s, offered, scalars, interpret=False):
        lb, flags = real(s, offered, scalars, interpret=True)
        return lb, flags.at[0].set(2.0)

    monkeypatch.setattr(dictionary, "block_ald_pallas", wrong)
    dictionary.pallas_agrees.cache_clear()
    with pytest.warns(RuntimeWarning, match="disagrees"):
        assert not dictionary.pallas_agrees("float64", interpret=True)
    monkeypatch.setattr(dictionary, "block_ald_pallas", lambda *a, **k: 1 / 0)
    dictionary.pallas_agrees.cache_clear()
    with pytest.warns(RuntimeWarning, match=r"does not run here for float64 \(ZeroDivisionError: "
                      r"division by zero\)"):
        assert not dictionary.pallas_agrees("float64", interpret=True)
    dictionary.pallas_agrees.cache_clear()


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_growth_kernel_lowers_to_triton_without_boolean_constants(x64, capsys, dtype):
    """The growth kernel lowered for a GPU's Triton compiler (on this CPU, through
    ``jax.export``; the IR is printed by ``debug=True``) holds no boolean constants: Pallas'
    Triton lowering typed a select between two Python scalars as booleans, which made float64
    fail to compile on the GPU and float32 lose the buffer-full flag (README, "The dictionary").
    Skipped where this jax cannot lower Pallas to Triton here."""
    import jax.export

    import kdpp_jax.dictionary as dictionary

    try:
        from jax.experimental.pallas import triton as pl_triton
    except ImportError:  # pragma: no cover - a jax without the Triton backend
        pytest.skip("no Pallas Triton backend in this jax")

    call = functools.partial(dictionary.block_ald_pallas, debug=True,
                             compiler_params=pl_triton.CompilerParams())
    try:
        jax.export.export(jax.jit(call), platforms=["cuda"])(
            *dictionary.pallas_probe_block(dtype))
    except Exception:  # noqa: BLE001 - the Triton custom call cannot be serialised: expected
        pass
    ir = capsys.readouterr().out
    if "tt.func" not in ir:
        pytest.skip("this jax did not lower the kernel to Triton IR here")
    assert not re.search(r"constant (false|true)|value = (false|true)", ir)
