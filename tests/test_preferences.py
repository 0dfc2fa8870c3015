import jax
import jax.numpy as jnp
import numpy as np
from conftest import jit_grow, np_product_gram

from kdpp_jax.dictionary import empty_dictionary
from kdpp_jax.kernels import KernelParams
from kdpp_jax.preferences import action_preferences, action_preferences_direct

PARAMS = KernelParams(1.2, 3.0)


def setup(rng, capacity=64, dtype=jnp.float64):
    codes = np.array([[i, j] for i in (-1, 0, 1) for j in (-1, 0, 1)], float)  # 9 actions
    s = rng.uniform(-1, 1, size=(60, 3))
    a = codes[rng.integers(0, 9, size=60)]
    d, _ = jit_grow(empty_dictionary(capacity, 3, 2, dtype), s, a, jnp.ones(60, bool),
                    PARAMS, 1e-3, 1e-9)
    alpha = jnp.asarray(rng.normal(size=capacity), dtype)  # garbage in padding must be ignored
    return d, alpha, codes


def np_preferences(states, d, alpha, codes):
    """float64 numpy reference: Psi(s, a) = sum_m alpha_m k([s, a], x~_m) over the used points."""
    m, n = int(d.count), states.shape[0]
    return np.stack([np_product_gram(states, np.tile(c, (n, 1)), np.asarray(d.states[:m]),
                                     np.asarray(d.actions[:m]), 1.2, 3.0) @ np.asarray(alpha[:m])
                     for c in codes], axis=1)


def test_factored_equals_direct_and_reference(x64, rng, maybe_jit):
    d, alpha, codes = setup(rng)
    states = rng.uniform(-1, 1, size=(11, 3))
    fact = maybe_jit(action_preferences)(states, d, alpha, codes, PARAMS)
    direct = maybe_jit(action_preferences_direct)(states, d, alpha, codes, PARAMS)
    assert fact.shape == (11, 9)
    np.testing.assert_allclose(fact, direct, rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(fact, np_preferences(states, d, alpha, codes), rtol=1e-11,
                               atol=1e-12)


def test_float32_factored_close_to_direct(rng):
    d, alpha, codes = setup(rng, dtype=jnp.float32)
    states = jnp.asarray(rng.uniform(-1, 1, size=(20, 3)), jnp.float32)
    fact = action_preferences(states, d, alpha.astype(jnp.float32), codes, PARAMS)
    direct = action_preferences_direct(states, d, alpha.astype(jnp.float32), codes, PARAMS)
    np.testing.assert_allclose(fact, direct, rtol=1e-4, atol=1e-4)


def test_padding_capacity_does_not_change_preferences(x64, rng):
    d1, alpha1, codes = setup(np.random.default_rng(3), capacity=64)
    m = int(d1.count)
    # the same points in a bigger buffer whose padding holds garbage points and weights
    big = empty_dictionary(128, 3, 2, jnp.float64)._replace(count=d1.count)
    big = big._replace(states=big.states.at[:m].set(d1.states[:m]).at[m:].set(0.3),
                       actions=big.actions.at[:m].set(d1.actions[:m]).at[m:].set(1.0))
    alpha_big = jnp.concatenate([alpha1[:m], jnp.full((128 - m,), 7.0)])
    states = rng.uniform(-1, 1, size=(5, 3))
    np.testing.assert_allclose(action_preferences(states, d1, alpha1, codes, PARAMS),
                               action_preferences(states, big, alpha_big, codes, PARAMS), rtol=1e-12)


def test_streamed_equals_factored(x64, rng):
    from kdpp_jax.preferences import action_preferences_streamed

    d, alpha, codes = setup(rng)
    states = rng.uniform(-1, 1, size=(23, 3))  # not a multiple of the chunk: padded
    full = action_preferences(states, d, alpha, codes, PARAMS)
    streamed = action_preferences_streamed(states, d, alpha, codes, PARAMS, chunk=5)
    assert streamed.shape == (23, 9)
    np.testing.assert_allclose(streamed, full, rtol=1e-13, atol=1e-13)


def test_fused_kernel_equals_reference_with_padding_and_tiles(x64, rng):
    """The Pallas kernel (interpret mode here) against the numpy product-kernel reference: states,
    dictionary rows and actions that are not whole blocks, garbage in the dictionary's padding,
    and more actions than one tile (12 actions in tiles of 8)."""
    from kdpp_jax.preferences import action_preferences_fused

    d, alpha, codes = setup(rng)  # capacity 64, count < 64, garbage alpha in the padding
    codes = np.concatenate([codes, codes[:3] * 0.5])  # 12 actions
    states = rng.uniform(-1, 1, size=(21, 3))
    fused = action_preferences_fused(states, d, alpha, codes, PARAMS, blocks=(16, 16, 8),
                                     interpret=True)
    assert fused.shape == (21, 12)
    ref = np_preferences(states, d, alpha, codes)
    np.testing.assert_allclose(fused, ref, rtol=1e-11, atol=1e-12)
    # the default blocks (one tile of 16 actions) give the same; interpret=None: compiled on a
    # GPU, interpreted elsewhere
    np.testing.assert_allclose(action_preferences_fused(states, d, alpha, codes, PARAMS), ref,
                               rtol=1e-11, atol=1e-12)


def test_fused_probe_agrees_in_interpret_mode(x64):
    from kdpp_jax.preferences import fused_agrees

    fused_agrees.cache_clear()
    assert fused_agrees("float64", interpret=True)
    fused_agrees.cache_clear()  # and from inside a trace, where it must still see concrete values
    seen = []
    jax.jit(lambda x: seen.append(fused_agrees("float64", interpret=True)) or x)(1.0)
    assert seen == [True]


def test_fused_kernel_precisions(x64, rng):
    """``precision = "tf32x3"`` is a float32 form (Triton's TF32x3 dots on a GPU; interpreted
    here it runs as true float32, the same values as ``"highest"``); the probe answers for it, and
    a name it does not know, or tf32x3 in float64, is refused."""
    import pytest

    from kdpp_jax.preferences import action_preferences_fused, fused_agrees

    d, alpha, codes = setup(rng, dtype=jnp.float32)
    codes = np.asarray(codes, np.float32)
    states = rng.uniform(-1, 1, size=(21, 3)).astype(np.float32)
    params = KernelParams(np.float32(1.2), np.float32(3.0))
    args = (states, d, alpha, codes, params)
    high = action_preferences_fused(*args, interpret=True)
    split = action_preferences_fused(*args, interpret=True, precision="tf32x3")
    assert split.dtype == np.float32
    np.testing.assert_array_equal(split, high)
    ref = np_preferences(states.astype(np.float64), d, alpha, codes)
    np.testing.assert_allclose(split, ref, rtol=1e-4, atol=1e-5)
    fused_agrees.cache_clear()
    assert fused_agrees("float32", interpret=True, precision="tf32x3")
    with pytest.raises(ValueError, match="precision must be one of"):
        action_preferences_fused(*args, interpret=True, precision="tf32")
    with pytest.raises(ValueError, match="float32 form"):
        action_preferences_fused(states.astype(np.float64), d, alpha, codes, PARAMS,
                                 interpret=True, precision="tf32x3")


def test_fused_tiles_and_launch_settings(x64, rng, monkeypatch):
    """The TF32x3 form's wider state tiles and Triton launch apply only where the action tile is
    at most 64 wide; launch settings reach ``pallas_call`` only when compiled, and tiles and
    launch settings never change a result (interpret mode, float32)."""
    from kdpp_jax.preferences import (
        FUSED_BLOCK_N,
        FUSED_TF32X3_BLOCK_N,
        FUSED_TF32X3_LAUNCH,
        _launch_settings,
        action_preferences_fused,
        fused_blocks,
        fused_launch,
    )

    assert fused_blocks(41, "tf32x3")[0] == FUSED_TF32X3_BLOCK_N
    assert fused_launch(41, "tf32x3") == FUSED_TF32X3_LAUNCH
    for a, prec in [(625, "tf32x3"), (41, "highest"), (625, "highest")]:
        assert fused_blocks(a, prec)[0] == FUSED_BLOCK_N and fused_launch(a, prec) == (None, None)
    assert fused_blocks(625, "tf32x3")[2] == 128 and fused_blocks(41, "tf32x3")[2] == 64
    assert _launch_settings(True, 4, 1) == {} and _launch_settings(False, None, None) == {}
    params = _launch_settings(False, 8, 2)["compiler_params"]
    assert (params.num_warps, params.num_stages) == (8, 2)

    from kdpp_jax import preferences

    d, alpha, codes = setup(rng, dtype=jnp.float32)
    codes = np.asarray(codes, np.float32)
    states = rng.uniform(-1, 1, size=(150, 3)).astype(np.float32)  # > one 128-state tile
    p32 = KernelParams(np.float32(1.2), np.float32(3.0))

    # which launch settings reach pallas_call: the tuned ones for the default tiles, each one
    # the caller sets kept, none added to tiles the caller chose
    seen = []
    real = preferences._launch_settings
    monkeypatch.setattr(preferences, "_launch_settings",
                        lambda i, w, s: seen.append((w, s)) or real(i, w, s))
    for kw in [{}, {"num_warps": 8}, {"num_stages": 3}, {"blocks": (32, 64, 16)}]:
        action_preferences_fused(states, d, alpha, codes, p32, interpret=True,
                                 precision="tf32x3", **kw)
    action_preferences_fused(states, d, alpha, codes, p32, interpret=True)  # highest: untuned
    assert seen == [FUSED_TF32X3_LAUNCH, (8, FUSED_TF32X3_LAUNCH[1]),
                    (FUSED_TF32X3_LAUNCH[0], 3), (None, None), (None, None)]
    monkeypatch.setattr(preferences, "_launch_settings", real)
    base = action_preferences_fused(states, d, alpha, codes, p32, interpret=True)
    for blocks, nw, ns in [((128, 32, 16), 4, 1), ((32, 64, 16), 8, None), (None, 2, 3)]:
        out = action_preferences_fused(states, d, alpha, codes, p32, blocks=blocks,
                                       interpret=True, precision="tf32x3", num_warps=nw,
                                       num_stages=ns)
        np.testing.assert_allclose(out, base, rtol=1e-5, atol=1e-6)
