"""The two forms of the triangular solves against the dictionary factor (kdpp_jax.linalg)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.scipy.linalg import solve_triangular

from kdpp_jax import linalg
from kdpp_jax.kernels import HIGHEST
from kdpp_jax.linalg import (
    blocked_cholesky,
    blocked_lower_solve,
    blocked_lower_transposed_solve,
    cholesky_in_place,
    extend_lower_inverse,
    factor_solve,
    lower_inverse,
    lower_inverse_by_solve,
    lower_solve,
    uses_blocked,
)


def diagonal_solves(monkeypatch, f) -> int:
    """How many triangular solves ``f()`` calls (the blocked form: one per diagonal block)."""
    calls = []

    def counting(*args, **kwargs):
        calls.append(args[0].shape)
        return solve_triangular(*args, **kwargs)

    with monkeypatch.context() as m:
        m.setattr(linalg, "solve_triangular", counting)
        f()
    return len(calls)


def primitive_count(f, *args, name: str = "triangular_solve") -> int:
    """How many ``name`` operations the jaxpr of ``f(*args)`` holds, nested jaxprs included (a
    Python-call count would also see the traces that ``custom_vmap`` makes of its primal)."""
    from jax.extend.core import ClosedJaxpr, Jaxpr

    def count(jaxpr):
        n = 0
        for eqn in jaxpr.eqns:
            n += eqn.primitive.name == name
            for v in eqn.params.values():
                for sub in v if isinstance(v, (tuple, list)) else (v,):
                    if isinstance(sub, (ClosedJaxpr, Jaxpr)):
                        n += count(sub.jaxpr if isinstance(sub, ClosedJaxpr) else sub)
        return n

    return count(jax.make_jaxpr(f)(*args).jaxpr)


def factor(rng, c):
    a = rng.normal(size=(c, c))
    return np.linalg.cholesky(a @ a.T / c + np.eye(c))


@pytest.mark.parametrize("block", [16, 70, 128])  # a short last block, one block, one too big
def test_blocked_solves_match_float64_reference(x64, rng, block):
    chol, rhs = factor(rng, 70), rng.normal(size=(70, 9))
    got = blocked_lower_solve(jnp.asarray(chol), jnp.asarray(rhs), HIGHEST, block=block)
    np.testing.assert_allclose(got, np.linalg.solve(chol, rhs), rtol=1e-11, atol=1e-12)
    got = blocked_lower_transposed_solve(jnp.asarray(chol), jnp.asarray(rhs), HIGHEST, block=block)
    np.testing.assert_allclose(got, np.linalg.solve(chol.T, rhs), rtol=1e-11, atol=1e-12)


def test_lower_solve_forms_agree(x64, rng, monkeypatch):
    monkeypatch.setattr(linalg, "SOLVE_BLOCK", 8)
    chol, rhs = jnp.asarray(factor(rng, 30)), jnp.asarray(rng.normal(size=(30, 4)))
    for transpose in (False, True):
        ref = lower_solve(chol, rhs, transpose=transpose)
        for b in (rhs, rhs[:, 0]):  # a matrix and a vector right-hand side
            f = jax.jit(lambda c, r, t=transpose: lower_solve(c, r, HIGHEST, "blocked", t))
            got = f(chol, b)
            np.testing.assert_allclose(got, ref if b.ndim == 2 else ref[:, 0], rtol=1e-11)
    assert diagonal_solves(monkeypatch, lambda: lower_solve(chol, rhs, HIGHEST, "blocked")) == 4


@pytest.mark.parametrize("c, block", [(64, 16), (70, 16), (40, 32)])  # whole blocks, a short last
def test_block_substitution_matches_float64_reference(x64, rng, c, block):
    chol, b = factor(rng, c), rng.normal(size=c)
    for transpose, want in ((False, np.linalg.solve(chol, b)), (True, np.linalg.solve(chol.T, b))):
        got = jax.jit(lambda l, r, t=transpose: linalg.block_substitution(l, r, block, t))(
            jnp.asarray(chol), jnp.asarray(b))
        np.testing.assert_allclose(got, want, rtol=1e-11, atol=1e-12)
    full, rest = linalg.diagonal_block_inverses(jnp.asarray(chol), block)
    assert full.shape == (c // block, block, block)
    assert (rest is None) == (c % block == 0)
    k = (c // block - 1) * block  # the last whole block
    np.testing.assert_allclose(full[-1], np.linalg.inv(chol[k:k + block, k:k + block]),
                               rtol=1e-11, atol=1e-12)


def test_block_substitution_float32_and_seeds_vmapped(rng):
    """float32 near the float32 triangular solve's error, and vmapped over seeds (as the learner
    runs ten seeds) each seed's own solve."""
    chols = np.stack([factor(rng, 96) for _ in range(3)])
    bs = rng.normal(size=(3, 96))
    want = np.stack([np.linalg.solve(chols[i].T, np.linalg.solve(chols[i], bs[i]))
                     for i in range(3)])

    def two(sub):
        def f(l, b):
            return sub(l, sub(l, b, False), True)
        return jax.jit(jax.vmap(f))

    sub = lambda l, b, t: linalg.block_substitution(l, b, 32, t)  # noqa: E731
    tri = lambda l, b, t: solve_triangular(l, b, lower=True, trans=1 if t else 0)  # noqa: E731
    args = (jnp.asarray(chols, jnp.float32), jnp.asarray(bs, jnp.float32))
    err = lambda x: np.max(np.abs(np.asarray(x, np.float64) - want)) / np.max(np.abs(want))  # noqa: E731
    got, ref = err(two(sub)(*args)), err(two(tri)(*args))
    assert got < 1e-5 and got < 10 * ref + 1e-7, (got, ref)


def test_vector_solves_take_the_backend_rule(x64, rng, monkeypatch):
    """lower_solve takes block_substitution for a vector where VECTOR_SOLVE_BLOCKS names a block
    for the backend, the order and one system, one triangular solve for a matrix and elsewhere;
    the regression's dual weights agree either way."""
    from kdpp_jax.regression import dual_weights

    assert linalg.vector_solve_block(4096) is None
    assert linalg.vector_solve_block(1792, batched=True) == (
        128 if jax.default_backend() == "gpu" else None)
    monkeypatch.setattr(linalg, "VECTOR_SOLVE_BLOCKS",
                        {jax.default_backend(): {"single": ((40, 8), (1 << 62, 32))}})
    assert [linalg.vector_solve_block(c) for c in (8, 16, 40, 63, 64, 100)] == [
        None, 8, 8, None, 32, 32]
    assert linalg.vector_solve_block(64, batched=True) is None
    chol, fac = jnp.asarray(factor(rng, 70)), jnp.asarray(factor(rng, 70))
    rhs = jnp.asarray(rng.normal(size=(70, 3)))
    assert diagonal_solves(monkeypatch, lambda: lower_solve(chol, rhs[:, 0])) == 2  # whole blocks, rest
    assert diagonal_solves(monkeypatch, lambda: lower_solve(chol, rhs)) == 1
    got = dual_weights(chol, fac, rhs[:, 0])
    monkeypatch.setattr(linalg, "VECTOR_SOLVE_BLOCKS", {})
    assert diagonal_solves(monkeypatch, lambda: lower_solve(chol, rhs[:, 0])) == 1
    np.testing.assert_allclose(got, dual_weights(chol, fac, rhs[:, 0]), rtol=1e-10)


def test_vector_solves_of_a_batch_take_the_batched_rule(x64, rng, monkeypatch):
    """Vmapped over factors (as seeds are), a vector solve takes the backend's batched rule and
    one system its single rule; vmapped over vectors against one factor, one solve against their
    matrix. Each equals numpy's solve, inside a vmapped while_loop (the learner's jitter retry)
    as well."""
    from kdpp_jax.regression import dual_weights

    monkeypatch.setattr(linalg, "VECTOR_SOLVE_BLOCKS",
                        {jax.default_backend(): {"batched": ((1 << 62, 16),)}})
    chols = np.stack([factor(rng, 70) for _ in range(3)])
    bs = rng.normal(size=(3, 70))
    want = np.stack([np.linalg.solve(chols[i].T, np.linalg.solve(chols[i], bs[i]))
                     for i in range(3)])
    one = np.stack([np.linalg.solve(chols[0], b) for b in bs])
    lc, lb = jnp.asarray(chols), jnp.asarray(bs)

    def two(l, b):
        return lower_solve(l, lower_solve(l, b), transpose=True)

    # 4 whole 16-row blocks and a short one: one batched solve for the whole blocks' inverses and
    # one for the rest's, per solve; the single system, no rule: one solve each
    assert primitive_count(jax.vmap(two), lc, lb) == 4
    assert primitive_count(two, lc[0], lb[0]) == 2
    assert primitive_count(jax.vmap(lower_solve, (None, 0)), lc[0], lb) == 1
    np.testing.assert_allclose(jax.jit(jax.vmap(two))(lc, lb), want, rtol=1e-10)
    np.testing.assert_allclose(jax.jit(jax.vmap(lower_solve, (None, 0)))(lc[0], lb), one,
                               rtol=1e-10)

    def in_loop(l, b):  # a data-dependent loop around the solve, vmapped: a batched predicate
        def body(carry):
            k, x = carry
            return k + 1, two(l, b)
        return jax.lax.while_loop(lambda c: c[0] < 1 + (b[0] > 0), body, (0, jnp.zeros_like(b)))[1]

    np.testing.assert_allclose(jax.jit(jax.vmap(in_loop))(lc, lb), want, rtol=1e-10)
    wd = jax.jit(jax.vmap(dual_weights))(lc, lc[::-1], lb)
    np.testing.assert_allclose(
        wd, [np.linalg.solve(chols[i].T, np.linalg.solve(chols[2 - i].T, np.linalg.solve(
            chols[2 - i], bs[i]))) for i in range(3)], rtol=1e-9)


@pytest.mark.parametrize("method, leaf", [("xla", 8), ("xla", 256), ("blocked", 16)])
def test_factor_inverse_solves_match_float64_reference(x64, rng, method, leaf):
    """``lower_inverse`` (recursive halving down to ``leaf`` rows: 8 gives four levels of 70
    rows split unevenly, 256 one solve; either solve form at the leaves) and the products with
    it (``run.gram_inverse``) give the solves of a float64 reference; ``factor_solve`` without an
    inverse is the solve."""
    chol, rhs = factor(rng, 70), rng.normal(size=(70, 9))
    inv = jax.jit(lower_inverse, static_argnums=(1, 2, 3))(jnp.asarray(chol), HIGHEST, method,
                                                          leaf)
    np.testing.assert_allclose(inv, np.linalg.inv(chol), rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(lower_inverse_by_solve(jnp.asarray(chol)), np.linalg.inv(chol),
                               rtol=1e-11, atol=1e-12)
    assert float(jnp.abs(jnp.triu(inv, 1)).max()) == 0.0  # lower triangular
    for transpose, ref in ((False, np.linalg.solve(chol, rhs)),
                           (True, np.linalg.solve(chol.T, rhs))):
        for inv_ in (inv, None):
            got = factor_solve(jnp.asarray(chol), jnp.asarray(rhs), HIGHEST, method, transpose,
                               inv=inv_)
            np.testing.assert_allclose(got, ref, rtol=1e-11, atol=1e-12)


@pytest.mark.parametrize("c, parts", [(70, 1), (70, 2), (70, 4), (70, 3), (70, 8), (70, 40),
                                      (5, 4)])
def test_lower_triangular_product_is_the_full_product(x64, rng, c, parts):
    """``lower_triangular_product`` in row blocks (that divide C or not; more blocks than C / 2
    rows take one matmul) is the full product with the lower-triangular matrix, plain and
    transposed, to rounding; ``inverse_solve`` passes ``parts`` on and multiplies vectors
    whole; bad counts are refused."""
    from kdpp_jax.linalg import inverse_solve, lower_triangular_product

    t, b = np.tril(rng.normal(size=(c, c))), rng.normal(size=(c, 9))
    for transpose in (False, True):
        ref = (t.T if transpose else t) @ b
        got = lower_triangular_product(jnp.asarray(t), jnp.asarray(b), HIGHEST, parts, transpose)
        np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12)
        got = inverse_solve(jnp.asarray(t), jnp.asarray(b), HIGHEST, transpose, parts)
        np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(inverse_solve(jnp.asarray(t), jnp.asarray(b[:, 0]), HIGHEST,
                                                 transpose, parts), ref[:, 0], rtol=1e-12)
    with pytest.raises(ValueError, match="parts"):
        lower_triangular_product(jnp.asarray(t), jnp.asarray(b), HIGHEST, 0)


def test_lower_triangular_product_skips_the_zero_blocks(monkeypatch):
    """In 4 row blocks of a 64 x 64 triangle the products read 16, 32, 48 and 64 of its columns:
    10 of 16 blocks' FLOPs (what makes it faster than one full product); a matrix too small for
    the blocks takes one product; ``inverse_solve`` passes ``parts`` on."""
    from kdpp_jax import linalg

    shapes = []
    real = jnp.matmul
    monkeypatch.setattr(linalg.jnp, "matmul", lambda a, b, **k: shapes.append(a.shape) or real(
        a, b, **k))
    linalg.lower_triangular_product(jnp.eye(64), jnp.ones((64, 3)), HIGHEST, 4)
    assert shapes == [(16, 16), (16, 32), (16, 48), (16, 64)]
    shapes.clear()
    linalg.lower_triangular_product(jnp.eye(64), jnp.ones((64, 3)), HIGHEST, 4, transpose=True)
    assert shapes == [(16, 64), (16, 48), (16, 32), (16, 16)]
    shapes.clear()  # fewer than 2 rows a block: one product
    linalg.lower_triangular_product(jnp.eye(5), jnp.ones((5, 3)), HIGHEST, 4)
    assert shapes == [(5, 5)]
    shapes.clear()  # inverse_solve passes its parts on, and takes the backend's without them
    linalg.inverse_solve(jnp.eye(64), jnp.ones((64, 3)), HIGHEST, parts=2)
    assert shapes == [(32, 32), (32, 64)]
    shapes.clear()
    linalg.inverse_solve(jnp.eye(64), jnp.ones((64, 3)), HIGHEST)
    assert len(shapes) == linalg.inverse_parts()


def padded_factor(rng, c, count):
    """A lower factor of ``count`` rows padded with the identity to ``C``, as the dictionary's."""
    chol = np.eye(c)
    chol[:count, :count] = factor(rng, count)
    return chol


@pytest.mark.parametrize("start, block, method", [(0, 8, "xla"), (13, 8, "xla"), (40, 32, "xla"),
                                                  (13, 128, "xla"), (61, 8, "xla"),
                                                  (13, 8, "blocked")])
def test_extended_inverse_matches_float64_reference(x64, rng, start, block, method):
    """``extend_lower_inverse`` from the inverse of the leading ``start`` rows (the rows after
    them up to the padding stale: those of another matrix) gives numpy's inverse of the whole factor, 61 rows
    padded with the identity to 70: new rows in several steps of 8, one short step (32), one
    step wider than the factor (128), none (start = count); either solve form for the steps'
    diagonal blocks."""
    c, count = 70, 61
    chol = padded_factor(rng, c, count)
    ref = np.linalg.inv(chol)
    stale = np.tril(rng.normal(size=(c, c)))
    stale[:start] = np.linalg.inv(chol[:start, :start]) @ np.eye(start, c) if start else 0.0
    stale[count:] = np.eye(c)[count:]  # the padding rows, as the learner keeps them
    f = jax.jit(extend_lower_inverse, static_argnums=(4, 5, 6))
    got = f(jnp.asarray(stale if start < count else ref), jnp.asarray(chol), start, count,
            block, HIGHEST, method)
    np.testing.assert_allclose(got, ref, rtol=1e-11, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(got)[count:], np.eye(c)[count:])  # the padding
    assert float(jnp.abs(jnp.triu(got, 1)).max()) == 0.0  # lower triangular, exactly
    # grown in two pieces, the second from the first's result: the same inverse
    mid = (start + count) // 2
    two = f(f(jnp.asarray(stale), jnp.asarray(chol), start, mid, block, HIGHEST, method),
            jnp.asarray(chol), mid, count, block, HIGHEST, method)
    np.testing.assert_allclose(two, ref, rtol=1e-11, atol=1e-12)


def test_float32_algorithm_selects_the_blocked_form(rng):
    """A dot algorithm as precision takes the blocked form (its matrix products compile on the
    CPU too); the result is float32-accurate against float64."""
    preset = jax.lax.DotAlgorithmPreset.BF16_BF16_F32_X6
    assert uses_blocked(preset, "xla") and uses_blocked(HIGHEST, "blocked")
    assert not uses_blocked(HIGHEST, "xla")
    chol, rhs = factor(rng, 300), rng.normal(size=(300, 40))
    c32, r32 = jnp.asarray(chol, jnp.float32), jnp.asarray(rhs, jnp.float32)
    got = jax.jit(lambda c, r: lower_solve(c, r, preset))(c32, r32)
    assert diagonal_solves(pytest.MonkeyPatch(), lambda: lower_solve(c32, r32, preset)) == 2
    ref = np.linalg.solve(chol, rhs)
    assert np.linalg.norm(got - ref) / np.linalg.norm(ref) < 1e-5


def test_unknown_form_is_an_error():
    with pytest.raises(ValueError, match="triangular solve must be one of"):
        lower_solve(jnp.eye(3), jnp.ones(3), HIGHEST, "cublas")
    with pytest.raises(ValueError, match="cholesky must be one of"):
        linalg.cholesky(jnp.eye(3), HIGHEST, "cusolver")


@pytest.mark.parametrize("block", [16, 70, 128])  # a short last block, one block, one too big
def test_blocked_cholesky_matches_float64_reference(x64, rng, block):
    a = rng.normal(size=(70, 75))
    spd = a @ a.T / 75 + 1e-3 * np.eye(70)
    got = np.asarray(jax.jit(lambda m: blocked_cholesky(m, HIGHEST, block))(jnp.asarray(spd)))
    ref = np.linalg.cholesky(spd)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * np.abs(ref).max())
    assert np.all(np.triu(got, 1) == 0)


@pytest.mark.parametrize("block", [16, 32, 70, 128])  # a short last block, one block, too big
def test_right_looking_cholesky_by_products_matches_float64_reference(x64, rng, block):
    """The right-looking form with the panels as products with the diagonal blocks' inverses:
    the factor of a moderately conditioned SPD matrix from its lower triangle (the upper one
    garbage), and under vmap a batch of different matrices."""
    from kdpp_jax.linalg import right_looking_cholesky_by_products

    def spd_of(seed):
        a = np.random.default_rng(seed).normal(size=(70, 75))
        return a @ a.T / 75 + 1e-3 * np.eye(70)

    spd = spd_of(0)
    ref = np.linalg.cholesky(spd)
    messy = np.tril(spd) + np.triu(rng.normal(size=spd.shape), 1)
    f = jax.jit(lambda x: right_looking_cholesky_by_products(x, block))
    got = np.asarray(f(jnp.asarray(messy)))
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-11 * np.abs(ref).max())
    assert np.all(np.triu(got, 1) == 0)
    batch = np.stack([spd_of(s) for s in (1, 2, 3)])
    got = np.asarray(jax.jit(jax.vmap(lambda x: right_looking_cholesky_by_products(x, block)))(
        jnp.asarray(batch)))
    for g, m in zip(got, batch):
        r = np.linalg.cholesky(m)
        np.testing.assert_allclose(g, r, rtol=0, atol=1e-11 * np.abs(r).max())


@pytest.mark.parametrize("block", [None, 16, 32, 70])  # one call, blocked twice, one call
def test_in_place_cholesky_matches_float64_reference(x64, rng, block):
    """The factor of the dual baselines' systems, as one call (from the upper triangle) and as
    the right-looking blocked form the CPU takes above CPU_POTRF_MAX rows (from the lower one):
    a symmetric matrix whose other triangle is garbage gives the same factor either way."""
    a = rng.normal(size=(70, 75))
    spd = a @ a.T / 75 + 1e-3 * np.eye(70)
    ref = np.linalg.cholesky(spd)
    blocked = block is not None and block < 70  # else one call
    keep = np.tril(spd) if blocked else np.triu(spd)  # the triangle that form reads
    messy = keep + (np.triu(rng.normal(size=spd.shape), 1) if blocked
                    else np.tril(rng.normal(size=spd.shape), -1))
    for m in (spd, messy):
        got = np.asarray(jax.jit(lambda x: cholesky_in_place(x, block))(jnp.asarray(m)))
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * np.abs(ref).max())
        assert np.all(np.triu(got, 1) == 0)


def test_blocked_cholesky_fails_like_xla_and_jitter_recovers(x64, rng, monkeypatch):
    """A matrix that is not positive definite in a late block gives non-finite entries (as
    ``jnp.linalg.cholesky``), and the jitter escalation then finds a finite factor."""
    from kdpp_jax.regression import cholesky_with_jitter

    monkeypatch.setattr(linalg, "SOLVE_BLOCK", 8)
    a = rng.normal(size=(30, 20))
    singular = a @ a.T  # rank 20 < 30: not positive definite, singular from row 20 on
    for method in linalg.CHOLESKY_FORMS:
        assert not np.all(np.isfinite(linalg.cholesky(jnp.asarray(-np.eye(30)), HIGHEST, method)))
        chol, info = jax.jit(lambda m, f=method: cholesky_with_jitter(m, method=f))(
            jnp.asarray(singular))
        assert bool(info.ok) and float(info.jitter) > 0
        np.testing.assert_allclose(chol @ chol.T, singular + float(info.jitter) * np.eye(30),
                                   rtol=0, atol=1e-9 * np.abs(singular).max())


def small_arm_learner(**forms):
    """A float64 KDPP learner of a 3-DOF arm, dictionary capacity 96 as one block (the whole
    capacity), 4 x 12 samples an iteration; ``forms``: make_learner's solve and factor."""
    from envs.arm import PlanarArm
    from kdpp_jax.learner import LearnerConfig, make_learner

    cfg = LearnerConfig(num_trajectories=4, steps_per_trajectory=12, test_steps=12,
                        max_iterations=3, dictionary_capacity=96, chunk_size=32,
                        state_length_scale=1.0)
    return make_learner(PlanarArm(3), cfg, dtype=jnp.float64, num_block_sizes=1, **forms)


#: a non-default form end to end, run with -m slow: each of its pieces is checked against numpy
#: in the default suite, which leaves these out to stay under 10 minutes on 2 cores
SLOW_END_TO_END = pytest.mark.slow


@SLOW_END_TO_END
def test_learner_with_blocked_solves_learns_the_same(x64, monkeypatch):
    """Three iterations of a small arm with every wide solve and the system's Cholesky factor
    blocked (8 rows per block, so the factor of capacity 96 takes 12; the factor left-looking),
    or with the factor right-looking by products and the vector solves by diagonal-block inverses
    (the GPU's form; 40-row blocks: two and a short last one), repeat the one-call learner to
    rounding. (The two forms of the last run share a learner: one compilation fewer; each form's
    own factor or solve is checked against numpy in this module.)"""
    monkeypatch.setattr(linalg, "SOLVE_BLOCK", 8)
    states = {}
    vector_blocks = {jax.default_backend(): {"single": ((1 << 62, 40),)}}
    for name, solve, factor in (("xla", "xla", "xla"), ("blocked", "blocked", "blocked"),
                                ("right_looking, vector blocks", "xla", "right_looking")):
        learner = small_arm_learner(solve=solve, factor=factor)  # 12 blocks of 8
        assert learner.block_sizes == (96,)
        step = jax.jit(learner.iteration)
        state = learner.init()
        with monkeypatch.context() as m:
            if "vector blocks" in name:
                m.setattr(linalg, "VECTOR_SOLVE_BLOCKS", vector_blocks)
                assert linalg.vector_solve_block(96) == 40
            for t in range(3):
                state, metrics = step(state, jax.random.PRNGKey(t))
                assert bool(metrics["solve_ok"])
        states[name] = state
    for form in ("blocked", "right_looking, vector blocks"):
        check_same_learning(learner, states["xla"], states[form])


def test_seeds_vmapped_take_the_batched_vector_solves(x64, monkeypatch):
    """The learner's iteration vmapped over seeds (as kdpp-train runs them on a GPU) takes the
    batched rule of VECTOR_SOLVE_BLOCKS through its loops and switches, one seed the single rule:
    each block-substitution solve of order 96 in 40-row blocks adds one solve (the short last
    block's inverse) to its jaxpr's triangular solves. A fresh learner for each rule: JAX caches
    the traces of a learner's loop bodies."""
    from kdpp_jax.blocks import SEED_AXIS
    from kdpp_jax.train import stack_states

    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    counts = {}
    for name in ("none", "batched", "single"):
        rules = {} if name == "none" else {name: ((1 << 62, 40),)}
        monkeypatch.setattr(linalg, "VECTOR_SOLVE_BLOCKS", {jax.default_backend(): rules})
        learner = small_arm_learner()
        seeds = jax.vmap(learner.iteration, axis_name=SEED_AXIS)
        counts[name] = (primitive_count(seeds, stack_states([learner.init()] * 2), keys),
                        primitive_count(learner.iteration, learner.init(), keys[0]))
    (vmapped, one) = counts["none"]
    assert counts["batched"][0] > vmapped and counts["batched"][1] == one, counts
    assert counts["single"][0] == vmapped and counts["single"][1] > one, counts


def test_batch_forms_split_a_batch_from_one_system(x64, rng, monkeypatch):
    """BATCH_FORMS' Cholesky form and inverse-product row blocks apply to a vmapped batch of
    systems only (one system keeps XLA's one call and one product), and both equal numpy's
    factor and product, the batch's in a vmapped while_loop too (the jitter retry's)."""
    monkeypatch.setattr(linalg, "SOLVE_BLOCK", 16)
    monkeypatch.setattr(linalg, "BATCH_FORMS",
                        {jax.default_backend(): {"cholesky": "blocked", "inverse_parts": 3}})
    assert linalg.inverse_parts(batched=True) == 3
    chols = np.stack([factor(rng, 70) for _ in range(3)])
    spd = chols @ np.swapaxes(chols, 1, 2)
    rhs = rng.normal(size=(3, 70, 5))
    mats, tri, b = jnp.asarray(spd), jnp.asarray(chols), jnp.asarray(rhs)
    chol = lambda m: linalg.cholesky(m)  # noqa: E731
    assert primitive_count(chol, mats[0], name="cholesky") == 1
    assert primitive_count(jax.vmap(chol), mats, name="cholesky") == 5  # 70 rows, 16 a block
    np.testing.assert_allclose(jax.jit(jax.vmap(chol))(mats), chols, rtol=0, atol=1e-12)

    def retried(m):  # a loop whose trip count differs per system, as the jitter retry's
        def body(carry):
            k, _ = carry
            return k + 1, linalg.cholesky(m + 0.0 * k)
        return jax.lax.while_loop(lambda c: c[0] < 1 + jnp.int32(m[0, 0] > spd[1, 0, 0]),
                                  body, (jnp.int32(0), jnp.zeros_like(m)))[1]

    np.testing.assert_allclose(jax.jit(jax.vmap(retried))(mats), chols, rtol=0, atol=1e-12)
    prod = lambda t, x: linalg.inverse_solve(t, x)  # noqa: E731
    single = primitive_count(prod, tri[0], b[0], name="dot_general")
    assert single == linalg.inverse_parts()
    assert primitive_count(jax.vmap(prod), tri, b, name="dot_general") == 3
    want = chols @ rhs
    np.testing.assert_allclose(jax.jit(jax.vmap(prod))(tri, b), want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(jax.vmap(prod, (None, 0))(tri[0], b), chols[0] @ rhs,
                               rtol=0, atol=1e-12)


@SLOW_END_TO_END
def test_seeds_vmapped_take_the_batch_forms(x64, monkeypatch):
    """Two seeds of the learner vmapped with BATCH_FORMS' blocked Cholesky and inverse products
    in parts (a learner with gram_inverse) learn what they learn without, and only the vmapped
    iteration holds the blocked factorisation; one seed keeps XLA's one call."""
    from kdpp_jax.blocks import SEED_AXIS
    from kdpp_jax.train import stack_states

    monkeypatch.setattr(linalg, "SOLVE_BLOCK", 32)
    keys = [jax.random.split(jax.random.PRNGKey(t), 2) for t in range(2)]
    out = {}
    for name in ("none", "batch forms"):
        forms = {"cholesky": "blocked", "inverse_parts": 2} if name != "none" else {}
        monkeypatch.setattr(linalg, "BATCH_FORMS", {jax.default_backend(): forms})
        learner = small_arm_learner(gram_inverse=True)
        seeds = jax.vmap(learner.iteration, axis_name=SEED_AXIS)
        state = stack_states([learner.init()] * 2)
        counts = (primitive_count(seeds, state, keys[0], name="cholesky"),
                  primitive_count(learner.iteration, learner.init(), keys[0][0], name="cholesky"))
        step = jax.jit(seeds)
        for k in keys:
            state, metrics = step(state, k)
            assert bool(jnp.all(metrics["solve_ok"]))
        out[name] = counts, state
    (vmapped, one), plain = out["none"]
    (vmapped_forms, one_forms), formed = out["batch forms"]
    assert vmapped_forms > vmapped and one_forms == one, (out["none"][0], out["batch forms"][0])
    for i in range(2):
        pick = lambda s: jax.tree_util.tree_map(lambda x: x[i], s)  # noqa: E731
        check_same_learning(learner, pick(plain), pick(formed))


def check_same_learning(learner, a, b):
    """Two learners' states after the same iterations: the same dictionary, ``P P^T`` and
    preferences (through ``learner``'s), up to rounding."""
    assert int(a.dictionary.count) == int(b.dictionary.count) > 20
    np.testing.assert_allclose(b.dictionary.chol, a.dictionary.chol, rtol=0, atol=1e-10)
    np.testing.assert_allclose(b.gram, a.gram, rtol=0, atol=1e-9 * float(jnp.abs(a.gram).max()))
    # alpha itself carries the factor's conditioning; the preferences it defines are what agree
    # (here 3e-9 to 1e-8 of the largest for every form against the one-call learner: rounding,
    # through a factor of condition number about 4e3 and its system's)
    obs = a.samples.obs[:int(a.samples.count)]
    psi = [learner.preferences_fn(s.dictionary, s.alpha, s.hyper.kernel)(obs) for s in (a, b)]
    np.testing.assert_allclose(psi[1], psi[0], rtol=0, atol=3e-8 * float(jnp.abs(psi[0]).max()))
