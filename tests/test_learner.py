import contextlib
import functools
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import enable_x64

from envs.arm import PlanarArm, end_effector
from kdpp_jax.blocks import leading_block_sizes
from kdpp_jax.learner import LearnerConfig, make_learner
from kdpp_jax.platform import batched_lapack_can_deadlock
from kdpp_jax.train import seed_batched, stack_states
from kdpp_jax.samples import append_samples, empty_store, next_state_piece, next_state_values
from kdpp_jax.rollout import Transitions

SMALL = dict(num_trajectories=6, steps_per_trajectory=15, test_steps=15, max_iterations=8,
             dictionary_capacity=256, chunk_size=64, state_length_scale=1.0,
             action_length_scale=4.0, eta=1e-4, eta_explore=0.1)


def run(learner, iterations, seed=0):
    state = learner.init()
    step = jax.jit(learner.iteration)
    out = []
    for t in range(iterations):
        state, m = step(state, jax.random.fold_in(jax.random.PRNGKey(seed), t))
        out.append(jax.device_get(m))
    return state, out


def test_iteration_traced_once():
    learner = make_learner(PlanarArm(2), LearnerConfig(**SMALL))
    _, metrics = run(learner, 3)
    assert learner.trace_count == 1
    assert [int(m["iteration"]) for m in metrics] == [0, 1, 2]
    assert [int(m["samples"]) for m in metrics] == [90, 180, 270]


def test_small_arm_improves():
    """A short end-to-end run (3-DOF: a 2-DOF arm cannot reach the paper's target): the greedy
    test return rises above its first value and the tip gets near the target."""
    learner = make_learner(PlanarArm(3), LearnerConfig(**SMALL))
    _, metrics = run(learner, 8)
    returns = [float(m["test_return"]) for m in metrics]
    assert all(bool(m["targets_finite"]) and bool(m["solve_ok"]) for m in metrics)
    assert max(returns[1:]) > returns[0] + 20.0, returns
    assert max(float(m["final_reward"]) for m in metrics) > -5.0
    # the per-step criterion of the test rollout is the arm's (reward above -1) at every step,
    # and test_reached says whether any step met it; the final step's is the success flag
    for m in metrics:
        np.testing.assert_array_equal(m["trace_success"], m["trace_reward"] > -1.0)
        assert bool(m["test_reached"]) == bool(np.any(m["trace_reward"] > -1.0))
        assert bool(m["success"]) == bool(m["trace_success"][-1])
        assert 0.0 <= float(m["policy_entropy"]) <= 1.0
    # t = 0's regression starts from Psi = 0; by the last iteration the soft-max is not uniform
    assert float(metrics[-1]["policy_entropy"]) < 1.0


def test_learner_takes_the_task_space_observation():
    """env.task_space_weight: the learner stores and grows its dictionary on the N + 2 numbers, and
    every stored observation is [theta, w * p_end] of its own angles."""
    w = 10.0
    env = PlanarArm(3, task_space_weight=w)
    state, metrics = run(make_learner(env, LearnerConfig(**SMALL)), 2)
    n, m = int(state.samples.count), int(state.dictionary.count)
    assert n == 180 and 0 < m and state.dictionary.states.shape[1] == 5
    obs = np.asarray(state.samples.obs[:n])
    np.testing.assert_allclose(obs[:, 3:], w * np.asarray(end_effector(obs[:, :3])), atol=1e-5)
    np.testing.assert_allclose(np.asarray(state.dictionary.states[:m, 3:]),
                               w * np.asarray(end_effector(state.dictionary.states[:m, :3])),
                               atol=1e-5)
    assert all(bool(x["targets_finite"]) and bool(x["solve_ok"]) for x in metrics)


@functools.lru_cache(maxsize=None)
def whole_capacity_run(capacity, dtype):
    """Three iterations of SMALL at ``capacity``, solved on the whole capacity (one leading
    block): the learner, its state and metrics (kept: two tests compare against the same run)."""
    dt = jnp.dtype(dtype)
    with jax.enable_x64(dt == jnp.float64):
        learner = make_learner(PlanarArm(2), LearnerConfig(**dict(
            SMALL, max_iterations=3, dictionary_capacity=capacity)), dtype=dt, num_block_sizes=1)
        assert learner.block_sizes == (capacity,)
        return (learner, *run(learner, 3))


def test_capacity_does_not_change_learning(x64):
    """Padding never changes a result: the same run at two dictionary capacities, each solved on
    its whole capacity (one leading block: the padding itself is what differs)."""
    (l1, s1, m1), (l2, s2, m2) = (whole_capacity_run(c, "float64") for c in (128, 256))
    m = int(s1.dictionary.count)
    assert m == int(s2.dictionary.count) < 128
    np.testing.assert_allclose(s1.gram[:m, :m], s2.gram[:m, :m], rtol=1e-12, atol=1e-12)
    # the preferences on the stored states (alpha itself is ill-conditioned: ~1e-6 apart)
    obs = s1.samples.obs[: int(s1.samples.count)]
    psi = [lr.preferences_fn(s.dictionary, s.alpha, s.hyper.kernel)(obs)
           for lr, s in ((l1, s1), (l2, s2))]
    np.testing.assert_allclose(psi[0], psi[1], rtol=1e-7, atol=1e-7 * float(jnp.abs(psi[1]).max()))
    for a, b in zip(m1, m2):
        np.testing.assert_allclose(a["test_return"], b["test_return"], rtol=1e-9)


# float32 with -m slow (about 20 s on 2 cores): the same code paths, float64 checks them exactly
@pytest.mark.parametrize("dtype", ["float64", pytest.param("float32", marks=pytest.mark.slow)])
def test_regression_on_the_leading_block_equals_the_whole_capacity(dtype):
    """The regression on the smallest leading block of dictionary slots holding the points gives
    the whole capacity's result (the slots past the count are padding), while the count passes
    through several block sizes; alpha and P P^T past the block are zero."""
    cfg = LearnerConfig(**dict(SMALL, max_iterations=3))
    dt = jnp.dtype(dtype)
    whole, s1, m1 = whole_capacity_run(256, dtype)
    with jax.enable_x64(dt == jnp.float64):
        counts = [int(m["dictionary_size"]) for m in m1]
        # set here, not left to the platform (the whole capacity where seeds are vmapped): each
        # regression on its own block, the first with no padding slot, the others with 3 and 1
        blocks = make_learner(PlanarArm(2), cfg, dtype=dt)
        blocks.block_sizes = (counts[0], counts[1] + 3, counts[2] + 1, 256)
        assert counts[0] < counts[1] < counts[2] < 200, counts
        s2, m2 = run(blocks, 3)
        assert [int(m["dictionary_size"]) for m in m2] == counts
        m = counts[-1]
        # float32: P P^T = (L^-1 K_MN)(L^-1 K_MN)^T is whitened by the dictionary's Cholesky
        # factor, so rounding that differs with the block size is amplified by cond(K_MM);
        # the two runs stayed within 2e-4 of the largest entry on an AMD EPYC but differed by
        # 4.0e-4 on an Intel Xeon (0.080 of 198.8), so the bound is the solve's 1e-3
        tol = 1e-10 if dt == jnp.float64 else 1e-3
        np.testing.assert_allclose(s2.gram, s1.gram, rtol=tol, atol=tol * float(
            jnp.abs(s1.gram).max()))
        assert not np.any(np.asarray(s2.alpha[m:])) and not np.any(np.asarray(s2.gram[m:]))
        obs = s1.samples.obs[: int(s1.samples.count)]
        psi = [lr.preferences_fn(s.dictionary, s.alpha, s.hyper.kernel)(obs)
               for lr, s in ((whole, s1), (blocks, s2))]
        scale = float(jnp.abs(psi[0]).max())
        np.testing.assert_allclose(psi[1], psi[0], rtol=0, atol=(1e-8 if tol < 1e-6 else 1e-2)
                                   * scale)
        for a, b in zip(m1, m2):
            np.testing.assert_allclose(b["test_return"], a["test_return"], rtol=tol ** 0.5)
            assert bool(b["solve_ok"]) and bool(b["targets_finite"])


@pytest.mark.skipif(batched_lapack_can_deadlock(),
                    reason="vmapped LAPACK can hang on this CPU (kdpp_jax.platform); run on a GPU")
def test_vmapped_seeds_share_the_block_of_the_largest_dictionary(x64):
    """Seeds vmapped as kdpp-train batches them (the seed axis): their regressions run on the
    block that holds the largest dictionary, with the results of the whole capacity."""
    cfg = LearnerConfig(**dict(SMALL, max_iterations=3))
    keys = jax.random.split(jax.random.PRNGKey(3), 3)
    out = []
    for n in (1, 8):
        learner = make_learner(PlanarArm(2), cfg, dtype=jnp.float64, num_block_sizes=n)
        assert learner.seed_batching == "vmap"
        if n > 1:  # 256 slots: below MIN_BLOCKED_CAPACITY, so set here
            learner.block_sizes = leading_block_sizes(256, 32, n)
        step = seed_batched(learner, learner.iteration)
        state = stack_states([learner.init() for _ in range(3)])
        for t in range(3):
            state, m = step(state, jax.vmap(lambda k: jax.random.fold_in(k, t))(keys))
        out.append((state, jax.device_get(m)))
    (s1, m1), (s8, m8) = out
    np.testing.assert_array_equal(m8["dictionary_size"], m1["dictionary_size"])
    assert int(jnp.max(s8.dictionary.count)) < 192  # below the capacity's last block
    np.testing.assert_allclose(s8.gram, s1.gram, rtol=1e-10, atol=1e-10 * float(
        jnp.abs(s1.gram).max()))
    np.testing.assert_allclose(m8["test_return"], m1["test_return"], rtol=1e-6)


def test_full_dictionary_keeps_running_and_says_so():
    cfg = LearnerConfig(**dict(SMALL, dictionary_capacity=90, state_length_scale=0.2))
    state, metrics = run(make_learner(PlanarArm(2), cfg), 3)
    assert int(state.dictionary.count) == 90
    assert bool(metrics[-1]["dictionary_full"]) and int(metrics[-1]["dictionary_rejected_full"]) > 0
    assert all(np.isfinite(float(m["test_return"])) for m in metrics)
    assert bool(jnp.all(jnp.isfinite(state.alpha)))


def test_sample_store_refuses_overflow_whole():
    store = empty_store(10, 2)
    batch = Transitions(jnp.ones((4, 2)), jnp.ones(4, jnp.int32), jnp.ones(4), jnp.ones((4, 2)))
    store, dropped = append_samples(store, batch)
    store, dropped = append_samples(store, batch)
    assert int(store.count) == 8 and int(dropped) == 0
    store, dropped = append_samples(store, batch)
    assert int(store.count) == 8 and int(dropped) == 4
    np.testing.assert_array_equal(store.reward, [1] * 8 + [0, 0])


@pytest.mark.parametrize("layout", ["trajectories", "shuffled"])
def test_next_state_values_read_the_next_row_and_evaluate_the_rest(rng, layout):
    """f(s') for 33 stored rows of 5-step trajectories (4 rows of padding): equal bit for bit to
    evaluating every next state, with only the 6 trajectory ends and the last row evaluated (two
    trips of a piece of 4); a shuffled store has every row evaluated, and is still exact."""
    rows, n, steps = 37, 33, 5
    obs = rng.normal(size=(rows, 2)).astype(np.float32)
    nxt = rng.normal(size=(rows, 2)).astype(np.float32)
    within = np.arange(rows - 1) % steps != steps - 1
    nxt[:-1][within] = obs[1:][within]
    if layout == "shuffled":
        perm = rng.permutation(n)
        obs[:n], nxt[:n] = obs[perm], nxt[perm]
    valid = np.arange(rows) < n

    def f(s):  # (R, 2) -> (R, 3), row by row
        return jnp.stack([jnp.sin(s[:, 0]), s[:, 0] * s[:, 1], jnp.exp(-s[:, 1])], axis=1)

    evaluated = []

    def evaluate(s):
        jax.debug.callback(lambda: evaluated.append(1))
        return f(s)

    for piece, trips in ((4, 2), (next_state_piece(rows, steps), 1)):
        evaluated.clear()
        got = jax.jit(lambda o, x, v: next_state_values(o, x, v, f(o), evaluate, piece))(
            obs, nxt, valid)
        want = np.where(valid[:, None], np.asarray(f(jnp.asarray(nxt))), 0.0)
        np.testing.assert_array_equal(got, want)
        if layout == "trajectories":
            assert len(evaluated) == trips, (piece, evaluated)
        else:
            assert len(evaluated) == -(-n // piece)
    assert next_state_piece(rows, steps) == 16 and next_state_piece(2048, 50) == 48
    # a row out of the mask is 0, and the row before it is evaluated, not read from it
    hole = valid.copy()
    hole[10] = False
    got = jax.jit(lambda o, x, v: next_state_values(o, x, v, f(o), f, 4))(obs, nxt, hole)
    want = np.where(hole[:, None], np.asarray(f(jnp.asarray(nxt))), 0.0)
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_the_learner_reads_next_states_from_the_next_rows(monkeypatch, dtype):
    """Both target passes (float64's kept system, float32's normal equations) go through
    next_state_values with the learner's piece: traced, not compiled."""
    import kdpp_jax.learner as learner_module

    pieces = []
    original = learner_module.next_state_values

    def spy(*args):
        pieces.append(args[-1])
        return original(*args)

    monkeypatch.setattr(learner_module, "next_state_values", spy)
    with enable_x64() if dtype == jnp.float64 else contextlib.nullcontext():
        learner = make_learner(PlanarArm(2), LearnerConfig(**SMALL), dtype=dtype)
        assert learner.next_piece == next_state_piece(64, 15) == 8
        jax.eval_shape(learner.iteration, learner.init(), jax.random.PRNGKey(0))
    assert pieces and set(pieces) == {8}


@pytest.mark.parametrize("rows,steps", [(64, 5), (2048, 50), (100, 100), (7, 3), (8, 1)])
def test_next_state_piece_holds_the_rest_of_any_chunk(rows, steps):
    """Wherever a chunk of ``rows`` starts in a store of whole ``steps``-step trajectories, its
    trajectory ends and its last row fit in one piece."""
    piece = next_state_piece(rows, steps)
    assert piece <= rows
    for start in range(steps):
        j = start + np.arange(rows)
        rest = (j % steps == steps - 1) | (np.arange(rows) == rows - 1)
        assert rest.sum() <= piece, (start, rest.sum(), piece)


def test_learner_never_imports_envs():
    root = pathlib.Path(__file__).resolve().parents[1] / "kdpp_jax"
    for path in root.glob("*.py"):
        text = path.read_text()
        assert "import envs" not in text and "from envs" not in text, path


@pytest.mark.parametrize("layout,next_piece", [("random", None), ("random", 8),
                                               ("trajectories", 8), ("trajectories", 16)])
def test_dpp_normal_equations_match_dense_reference(x64, rng, layout, next_piece):
    """Lines 16-20 streamed over chunks (the last one partly padding) against a dense float64
    evaluation of Eq. 9 and the subset-of-regressors solve; with ``next_piece`` the next states'
    preferences are read from the next rows where they are the next rows' states (5-step
    trajectories: 12 trajectory ends and the last row, 13 rows, in the first chunk of 64, so a
    piece of 8 takes two trips of the loop and one of ``next_state_piece(64, 5) = 16``, one)."""
    from conftest import jit_grow, np_product_gram

    from kdpp_jax.dictionary import empty_dictionary
    from kdpp_jax.kernels import KernelParams
    from kdpp_jax.learner import dpp_normal_equations
    from kdpp_jax.regression import solve_dual_weights

    params, gamma, eta, sigma = KernelParams(1.0, 2.0), 0.9, 0.5, 0.1
    codes = np.array([[-1.0], [0.0], [1.0]])
    n, cap = 90, 128
    obs = rng.uniform(-1, 1, size=(n, 2))
    nxt = obs + rng.normal(scale=0.1, size=(n, 2))
    if layout == "trajectories":  # as the rollouts store them: s'_j is s_{j+1} within one
        within = np.arange(n - 1) % 5 != 4
        nxt[:-1][within] = obs[1:][within]
    act = rng.integers(0, 3, size=n)
    rew = rng.normal(size=n)
    d, _ = jit_grow(empty_dictionary(64, 2, 1, jnp.float64), obs, codes[act], jnp.ones(n, bool),
                    params, 1e-3, 1e-9)
    m = int(d.count)
    alpha = jnp.asarray(np.concatenate([rng.normal(size=m), np.zeros(64 - m)]))
    pad = lambda x: np.concatenate([x, np.zeros((cap - n,) + x.shape[1:], x.dtype)])  # noqa: E731
    store = empty_store(cap, 2, jnp.float64)._replace(
        obs=jnp.asarray(pad(obs)), next_obs=jnp.asarray(pad(nxt)), action=jnp.asarray(pad(act), jnp.int32),
        reward=jnp.asarray(pad(rew)), count=jnp.int32(n))
    eqs, finite, sq = dpp_normal_equations(d, alpha, store, jnp.asarray(codes), params, gamma, eta,
                                           64, next_piece=next_piece)
    got, _ = solve_dual_weights(d.chol, eqs, sigma)

    ds, da, a_m = np.asarray(d.states[:m]), np.asarray(d.actions[:m]), np.asarray(alpha[:m])

    def psi(states):
        return np.stack([np_product_gram(states, np.tile(c, (len(states), 1)), ds, da, 1.0, 2.0) @ a_m
                         for c in codes], axis=1)

    def mop(p):
        w = np.exp(eta * (p - p.max(1, keepdims=True)))
        return (w / w.sum(1, keepdims=True) * p).sum(1)

    ps, pn = psi(obs), psi(nxt)
    y = ps[np.arange(n), act] + rew + gamma * mop(pn) - mop(ps)
    k = np_product_gram(obs, codes[act], ds, da, 1.0, 2.0)
    kmm = np_product_gram(ds, da, ds, da, 1.0, 2.0) + 1e-9 * np.eye(m)
    want = np.linalg.solve(k.T @ k + sigma**2 * kmm, k.T @ y)
    assert bool(finite)
    np.testing.assert_allclose(float(sq), y @ y, rtol=1e-10)
    # alpha itself is ill-determined (entries in the hundreds); the fitted values are not
    np.testing.assert_allclose(got[:m], want, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(k @ np.asarray(got[:m]), k @ want, rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(got[m:], 0.0)


@pytest.mark.parametrize("batching", ["vmap", "map"])
def test_run_batched_freezes_seeds_at_success(batching):
    """iterations_to_success is 1-based and a seed stops changing once it has succeeded; where
    seeds run one after another a frozen seed's iteration does not run at all."""
    from kdpp_jax.train import run_batched

    calls = []

    class Stub:  # a learner whose seed b succeeds at iteration target[b] (1-based)
        seed_batching = batching

        def iteration(self, state, key):
            t, target = state
            jax.debug.callback(lambda: calls.append(1))
            new = (t + 1, target)
            return new, {"success": t + 1 >= target, "t": t}

    state = (jnp.zeros(3, jnp.int32), jnp.array([2, 5, 99], jnp.int32))
    seen = []
    final, success_at = run_batched(Stub(), state, jax.random.split(jax.random.PRNGKey(0), 3), 6,
                                    lambda t, m, active, wall: seen.append(active.copy()))
    assert success_at == [2, 5, None]
    np.testing.assert_array_equal(final[0], [2, 5, 6])  # frozen at success
    assert len(seen) == 6 and seen[2].tolist() == [False, True, True]
    if batching == "map":
        assert len(calls) == 2 + 5 + 6  # the iterations of active seeds only


def test_seeds_mapped_in_place_equal_lax_map_and_donate_the_state():
    """The mapped seed batching (one seed after another, each new state written over the old
    one) gives what ``jax.lax.map`` gives, for a pytree state and metrics; with ``donate`` the
    compiled program's outputs alias the state passed in (XLA's memory analysis)."""
    from kdpp_jax.train import map_seeds_in_place

    class Mapped:
        seed_batching = "map"

    def fn(state, key, active):
        x, n = state
        y = jnp.where(active, jnp.tanh(x) @ x.T + jax.random.normal(key, x.shape), x)
        return (y, n + 1), {"norm": jnp.linalg.norm(y), "row": y[0]}

    b = 4
    state = (jax.random.normal(jax.random.PRNGKey(1), (b, 64, 64)), jnp.arange(b))
    keys = jax.random.split(jax.random.PRNGKey(2), b)
    active = jnp.array([True, False, True, True])
    want = jax.jit(lambda *a: jax.lax.map(lambda x: fn(*x), a))(state, keys, active)
    got = jax.jit(map_seeds_in_place(fn))(state, keys, active)
    close = functools.partial(np.testing.assert_allclose, rtol=1e-6)
    jax.tree_util.tree_map(close, got, want)
    step = seed_batched(Mapped(), fn, donate=True)
    memory = step.lower(state, keys, active).compile().memory_analysis()
    if memory is not None:
        assert memory.alias_size_in_bytes >= state[0].nbytes
    jax.tree_util.tree_map(close, step(state, keys, active), want)
    assert state[0].is_deleted()  # donated


def test_non_finite_targets_keep_the_last_good_alpha():
    """A NaN reward poisons the targets: the iteration flags it and keeps the previous alpha."""

    class NanArm(PlanarArm):
        def step(self, state, action):
            nxt = super().step(state, action)
            return nxt._replace(reward=jnp.where(nxt.obs[0] > 0.2, jnp.nan, nxt.reward))

    learner = make_learner(NanArm(2), LearnerConfig(**SMALL))
    state0 = learner.init()
    step = jax.jit(learner.iteration)
    state, m0 = step(state0, jax.random.PRNGKey(0))
    assert not bool(m0["targets_finite"]) and not bool(m0["solve_ok"]) and bool(m0["state_kept"])
    assert bool(jnp.all(state.alpha == 0.0))  # alpha_0 = 0 kept
    assert int(state.samples.count) == 0 and int(state.dictionary.count) == 0  # nothing stored
    assert int(state.iteration) == 1
    assert bool(jnp.all(jnp.isfinite(state.dictionary.chol)))


def test_exploration_temperature_schedules():
    from kdpp_jax.rollout import exploration_temperature

    got = [float(exploration_temperature(0.6, t)) for t in range(4)]
    np.testing.assert_allclose(got, [0.0, 0.6, 0.6, 0.6], rtol=1e-6)
    got = [float(exploration_temperature(0.6, t, "per_update")) for t in range(4)]
    np.testing.assert_allclose(got, [0.0, 0.6, 0.3, 0.2], rtol=1e-6)
    with pytest.raises(ValueError, match="unknown exploration schedule 'linear'"):
        exploration_temperature(0.6, 1, "linear")


def test_per_update_schedule_explores_as_eta_explore_over_t():
    """The learner with ``explore_schedule = "per_update"`` draws, at t = 2, the samples that the
    constant schedule draws with eta_explore / 2; with eta_explore itself they differ."""
    cfg = dict(SMALL, eta_explore=0.8, max_iterations=3)
    one_block = dict(num_block_sizes=1)  # the exploration alone is compared: less to compile
    scheduled = make_learner(PlanarArm(3), LearnerConfig(**cfg, explore_schedule="per_update"),
                             **one_block)
    constant = make_learner(PlanarArm(3), LearnerConfig(**cfg), **one_block)
    key = jax.random.PRNGKey(3)
    runs = {}
    for name, learner, halve in (("scheduled", scheduled, False), ("halved", constant, True),
                                 ("constant", constant, False)):
        state, step = learner.init(), jax.jit(learner.iteration)
        for t in range(3):
            if halve and t == 2:
                state = state._replace(hyper=state.hyper._replace(
                    eta_explore=state.hyper.eta_explore / 2))
            state, _ = step(state, jax.random.fold_in(key, t))
        runs[name] = np.asarray(state.samples.action[: int(state.samples.count)])
    np.testing.assert_array_equal(runs["scheduled"], runs["halved"])
    assert not np.array_equal(runs["scheduled"][-90:], runs["constant"][-90:])
