"""``kdpp-train CONFIG [--seeds K] [--out DIR] [--set section.key=value ...]``, or
``kdpp-train [CONFIG] --resume DIR [--force]``.

Runs KDPP (Algorithm 1), or the baseline ``algo.name`` names (:mod:`kdpp_jax.baselines`), on the
configured environment for K independent seeds, vmapped in one jitted program (one seed after
another inside it for the DPP/LSPI baselines), until every seed meets the environment's success
criterion in its greedy test rollout or ``kdpp.max_iterations`` is reached. A seed that has
succeeded is frozen (its state stops changing), so its dictionary size is the one at success.

Writes to DIR (default ``runs/<config name>``):

* ``config.json``: the resolved configuration;
* ``metrics.jsonl``: one line per (iteration, seed);
* ``summary.json``: success rate, iterations to success per seed (null where not reached), dictionary
  sizes, wall time, whether any buffer filled, the algorithm and its feature count, peak memory;
  for a baseline too large to run (:class:`kdpp_jax.baselines.Intractable`: its estimated dual
  system is above ``algo.max_dual_gb``, or its compiled iteration needs more memory than the device
  has, checked before the first iteration runs), ``"status": "intractable"`` and the reason
  instead, with no metrics;
* ``ckpt-NNNNN.npz``: the full learner state after NNNNN iterations, saved atomically after every
  iteration (the newest two are kept; :mod:`kdpp_jax.checkpoint`).

``--resume DIR`` continues from the newest good checkpoint in DIR (the config is DIR/config.json
unless CONFIG is given; a CONFIG that differs from the checkpoint's is refused unless ``--force``),
and gives the same metrics.jsonl and summary.json as an uninterrupted run (except wall times and
the memory keys, measurements of the processes: ``memory_by_piece`` lists each process's peak and,
for a resumed one, the device bytes in use right after the checkpoint was read (GPU only);
``peak_memory_bytes`` is the largest peak).
Ctrl-C (SIGINT) or SIGTERM (a scheduler's time limit, ``timeout``) stops after the iteration in
progress, with its checkpoint saved; a second signal stops at once.

Exit codes: 0 on a completed run (whatever its success rate) or an intractable baseline, 2 on a
bad config or command line, 130 when interrupted by SIGINT, 143 by SIGTERM.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from kdpp_jax.config import Config, ConfigError, config_from_dict, load_config, parse_override

def build_env(cfg: Config):
    """Constructs the configured environment; constructor errors become :class:`ConfigError`."""
    module = importlib.import_module(cfg.env["module"])
    try:
        return module.make(cfg.env_name, **cfg.env_kwargs)
    except (ValueError, TypeError) as e:
        raise ConfigError(f"env: {e}") from None


def cpu_model() -> str:
    """The host CPU's model name (``/proc/cpuinfo``), or ``platform.processor()``."""
    cpu = platform.processor() or "cpu"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return cpu


def device_description() -> str:
    import jax

    dev = jax.devices()[0]
    if dev.platform == "cpu":
        return f"cpu: {cpu_model()} ({os.cpu_count()} cores)"
    return f"{dev.platform}: {dev.device_kind}"


class Progress:
    """A one-line progress bar on stderr (redrawn in place on a terminal, a line per update else)."""

    def __init__(self, total: int, label: str, stream=sys.stderr):
        self.total, self.label, self.stream = total, label, stream
        self.tty = stream.isatty()

    def update(self, done: int, text: str) -> None:
        width = 24
        filled = int(width * done / self.total)
        bar = "#" * filled + "-" * (width - filled)
        line = f"{self.label} [{bar}] {done}/{self.total} {text}"
        if self.tty:
            self.stream.write("\r" + line[:200] + "\033[K")
            if done == self.total:
                self.stream.write("\n")
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _jsonable(x):
    x = np.asarray(x)
    if x.ndim:
        return [_jsonable(v) for v in x]
    if x.dtype == bool:
        return bool(x)
    if np.issubdtype(x.dtype, np.integer):
        return int(x)
    v = float(x)
    return v if math.isfinite(v) else None


def seed_batched(learner, fn, donate: bool = False):
    """``fn(state, *rest) -> (new_state, metrics)`` jitted over a leading seed axis of all its
    arguments, as ``kdpp-train`` batches seeds: ``vmap``, or one seed after another inside the
    program (:func:`map_seeds_in_place`) for a learner whose ``seed_batching`` is ``"map"``: the
    DPP/LSPI baselines' N x N temporaries are GBs per seed, and KDPP on a mesh spreads each seed's
    iteration over the devices. ``donate``: the stacked state passed in is donated (its buffers may
    hold the result; the caller must not use it again), so the mapped form needs no second copy
    of every seed's state. The program is compiled with the learner's ``compiler_options`` (XLA
    options, e.g. :func:`step_compiler_options`, which :func:`build_learner` sets; none: XLA's
    defaults)."""
    import functools

    import jax

    from kdpp_jax.blocks import SEED_AXIS

    jit = functools.partial(jax.jit, donate_argnums=(0,) if donate else (),
                            compiler_options=compiler_options_of(learner) or None)
    batching = getattr(learner, "seed_batching", "vmap")
    if batching == "sequential":  # one seed per program (kdpp-train's sub-runs)
        return jit(one_seed(fn))
    if batching == "map":
        return jit(map_seeds_in_place(fn))
    # the axis name lets the leading-block switches pick one size for the batch
    # (kdpp_jax.blocks.on_leading_block)
    return jit(jax.vmap(fn, axis_name=SEED_AXIS))


def one_seed(fn):
    """``fn(state, *rest) -> (new_state, metrics)`` over a leading seed axis of length 1: the
    axis dropped and put back (reshapes, no copies; :func:`map_seeds_in_place` slices and
    writes back the seed's state, which for an N x N factor in the state costs XLA two more
    N x N buffers, measured)."""
    import jax

    def run(state, *rest):
        def drop(x):
            if x.shape[0] != 1:
                raise ValueError(f"one seed per program, got a leading axis of {x.shape[0]}")
            return x[0]

        new, metrics = fn(*jax.tree_util.tree_map(drop, (state, *rest)))
        return jax.tree_util.tree_map(lambda x: x[None], (new, metrics))

    return run


def map_seeds_in_place(fn):
    """``fn(state, *rest) -> (new_state, metrics)`` over the leading seed axis, one seed after
    another (a ``scan`` over the seed indices), each seed's new state written over its old one in
    the stacked state.

    Why not ``jax.lax.map``: it stacks its outputs into new buffers, so a program holds every
    seed's state twice (measured by XLA's memory analysis of the 10-seed iteration of
    ``configs/arm100.toml`` on the CPU: 29.0 GB, of which 11.7 GB the states in and 11.7 GB out;
    donating the input does not help, ``lax.map`` still writes a new stack). Here the loop's carry
    is the stacked state itself, updated one seed's slice at a time, so with the input donated it
    is updated in place and the program holds the states once plus one seed's temporaries. The
    seeds are independent: the result is that of ``lax.map`` (tested)."""
    import jax
    import jax.numpy as jnp

    def seed(tree, i):
        return jax.tree_util.tree_map(lambda x: jax.lax.dynamic_index_in_dim(x, i, 0, False), tree)

    def put(stacked, i, tree):
        return jax.tree_util.tree_map(
            lambda s, x: jax.lax.dynamic_update_index_in_dim(s, x, i, 0), stacked, tree)

    def mapped(state, *rest):
        def body(st, i):  # the state is the carry; the metrics are stacked as the outputs
            new, metrics = fn(seed(st, i), *seed(rest, i))
            return put(st, i, new), metrics

        b = jax.tree_util.tree_leaves(state)[0].shape[0]
        return jax.lax.scan(body, state, jnp.arange(b))

    return mapped


class DoesNotFit(Exception):
    """The compiled iteration needs more memory than the device has (one-line message)."""

    def __init__(self, need: int, limit: int):
        super().__init__(f"the compiled iteration needs {need / 1e9:.1f} GB "
                         f"(XLA's memory analysis), more than the {limit / 1e9:.1f} GB the device "
                         "has")
        self.need, self.limit = need, limit


def device_memory_bytes() -> int | None:
    """What one program may use on the default device: the allocator's limit on a GPU, the
    machine's physical memory on the CPU; None where neither is known."""
    import jax

    stats = getattr(jax.devices()[0], "memory_stats", lambda: None)()
    if stats and stats.get("bytes_limit"):
        return int(stats["bytes_limit"])
    try:
        return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return None


def compiled_bytes(compiled) -> int | None:
    """Arguments, outputs and temporaries of a compiled program (``memory_analysis``), less what
    outputs alias of the arguments; None where the backend does not say."""
    try:
        m = compiled.memory_analysis()
    except Exception:  # noqa: BLE001 - not every backend implements it
        return None
    if m is None:
        return None
    return int(m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes
               - m.alias_size_in_bytes)


def iteration_step(learner, seeds: int):
    """The jitted ``(state, keys, active) -> (state, metrics)`` of :func:`run_batched` for a batch
    of ``seeds``, the state donated. A seed that is not ``active`` (it succeeded) keeps its state.

    One seed runs only while it has not succeeded, so its mask is always true and the step is
    its iteration alone: through the ``lax.cond`` XLA keeps a copy of the state beside the
    iteration (a DPP iteration with its kept N x N factor, N = 16384, float64, CPU: 2.53 N^2
    with the cond, 1.53 N^2 without; one-seed sub-runs are how such a learner runs its seeds)."""
    import jax
    import jax.numpy as jnp

    # jitted, so that the metrics' shapes below come from the trace the branch uses
    iterate = jax.jit(learner.iteration)

    def masked_iteration(state, key, active):
        # a frozen seed skips its iteration where seeds run one after another (the mapped
        # batching: a real branch); vmapped, both branches run and the result is selected
        def hold(s, k):
            _, shapes = iterate.eval_shape(s, k)
            return s, jax.tree_util.tree_map(lambda m: jnp.zeros(m.shape, m.dtype), shapes)

        return jax.lax.cond(active, iterate, hold, state, key)

    def unmasked_iteration(state, key, active):
        return iterate(state, key)

    return seed_batched(learner, masked_iteration if seeds > 1 else unmasked_iteration,
                        donate=True)


def _cached(learner, key, make):
    """``make()``, kept on ``learner`` under ``key``: the seeds that run as one-seed sub-runs of
    one learner share its compiled step (each compiled its own: 27 s of a 2-joint arm's 6 DPP
    iterations were one seed's compilation on the 2-core CPU)."""
    cache = learner.__dict__.setdefault("_compiled_steps", {})
    if key not in cache:
        cache[key] = make()
    return cache[key]


def run_batched(learner, state, seed_keys, max_iterations: int, on_iteration=None,
                start_iteration: int = 0, success_at=None, after_iteration=None,
                memory_limit: int | None = None):
    """Runs a batch of independent learners (leading axis B of ``state`` and ``seed_keys``) in one
    vmapped, jitted program until each succeeds or ``max_iterations`` pass (one seed after
    another, :func:`map_seeds_in_place`, instead of ``vmap`` for a learner whose
    ``seed_batching`` is ``"map"``). ``state`` is donated to the program: do not use it after the
    call (use the state returned).

    A learner that has succeeded is frozen: its state stops changing (mapped, it no longer runs
    its iteration; its metrics are then zeros). ``on_iteration(t, metrics,
    active, wall_s)`` is called after every iteration with host copies of the ``(B,)`` metrics,
    then ``after_iteration(t, state, success_at)`` with the state after iteration t (checkpoints).
    Iteration t uses the keys ``fold_in(seed_keys[b], t)``, so a run resumed with
    ``start_iteration`` (iterations already done) and the ``success_at`` of the interrupted run
    repeats the uninterrupted one.
    With ``memory_limit`` (bytes), the iteration is compiled ahead of its first call and
    :class:`DoesNotFit` raised, before anything runs, if XLA's memory analysis of it exceeds the
    limit (the compiled program is then the one that runs; one device only).
    Returns ``(final_state, success_at)`` with ``success_at[b]`` the 1-based iteration of the first
    successful test rollout, or None.
    """
    import jax
    import jax.numpy as jnp

    b = seed_keys.shape[0]
    step = _cached(learner, ("step", b), lambda: iteration_step(learner, b))
    if hasattr(learner, "place"):  # a sharded learner's state starts where it will stay
        state = learner.place(state)
    success_at = [None] * b if success_at is None else list(success_at)
    if memory_limit is not None and start_iteration < max_iterations:
        keys = jax.vmap(lambda kk: jax.random.fold_in(kk, start_iteration))(seed_keys)
        shapes = tuple((x.shape, str(x.dtype)) for x in jax.tree_util.tree_leaves(state))
        step = _cached(learner, ("compiled", b, shapes),
                       lambda: step.lower(state, keys, jnp.ones((b,), bool)).compile())
        need = compiled_bytes(step)
        if need is not None and need > memory_limit:
            raise DoesNotFit(need, memory_limit)
    for t in range(start_iteration, max_iterations):
        if all(s is not None for s in success_at):
            break
        active = np.array([s is None for s in success_at])
        keys = jax.vmap(lambda kk: jax.random.fold_in(kk, t))(seed_keys)
        t0 = time.perf_counter()
        state, metrics = step(state, keys, jnp.asarray(active))
        metrics = jax.device_get(metrics)
        wall = time.perf_counter() - t0
        for i in np.flatnonzero(active & np.asarray(metrics["success"])):
            success_at[i] = t + 1
        if on_iteration is not None:
            on_iteration(t, metrics, active, wall)
        if after_iteration is not None:
            after_iteration(t, state, success_at)
        if all(s is not None for s in success_at):
            break
    return state, success_at


def stack_states(states):
    """Stacks learner states (e.g. one per seed or hyperparameter setting) along a new axis."""
    import jax
    import jax.numpy as jnp

    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *states)


def build_learner(cfg: Config):
    """The learner ``algo.name`` names: KDPP, or a baseline of :mod:`kdpp_jax.baselines`.

    A baseline that cannot run on the environment raises :class:`ConfigError`; one whose system
    would not fit ``algo.max_dual_gb`` raises :class:`kdpp_jax.baselines.Intractable`."""
    import jax
    import jax.numpy as jnp

    if cfg.run.x64:
        jax.config.update("jax_enable_x64", True)
    from kdpp_jax.kernels import matmul_precision, precision_runs_here
    from kdpp_jax.learner import make_learner

    dtype = jnp.float64 if cfg.run.x64 else jnp.float32
    precision = matmul_precision(cfg.run.precision, dtype)
    if isinstance(precision, jax.lax.DotAlgorithmPreset):  # an algorithm, resolved for a GPU
        reason = precision_runs_here(precision, dtype)
        if reason is not None:
            raise ConfigError(f"run.precision = {cfg.run.precision!r} does not run on this "
                              f"{jax.default_backend()} ({reason})")
    name = cfg.algo.name
    if name == "kdpp":
        learner = make_learner(build_env(cfg), cfg.kdpp, precision, dtype, mesh=build_mesh(cfg),
                               solve=cfg.run.triangular_solve, factor=cfg.run.cholesky,
                               num_block_sizes=cfg.algo.num_block_sizes,
                               gram_block=cfg.run.gram_block, gram_inverse=cfg.run.gram_inverse)
    else:
        from kdpp_jax.baselines import make_baseline

        if build_mesh(cfg) is not None:
            raise ConfigError(f"algo.name = {name!r} runs on one device; set run.devices = 1")
        try:
            learner = make_baseline(name, build_env(cfg), cfg.kdpp, cfg.algo, precision, dtype)
        except ValueError as e:
            raise ConfigError(f"algo.name = {name!r}: {e}") from None
    learner.compiler_options = step_compiler_options(cfg.run.triton_gemm)
    return learner


#: XLA options of the seed-batched iteration (:func:`seed_batched`) per backend, unless
#: ``run.triton_gemm``. On a GPU XLA fuses matmuls with their neighbours into Triton kernels and
#: autotunes each fusion's tiling while compiling; without those fusions (cuBLAS for every matmul)
#: the first iteration compiled 1.9-2.8x faster and the later ones ran 0-5% slower, one NVIDIA H200
#: (2026-12-24, jax 0.11.2; docs/performance.md, "The compilation cache"): configs/arm4.toml one
#: seed 51.7 -> 26.9 s compile, 11.07 -> 11.33 ms an iteration; arm4 with run.gram_inverse 61.1
#: -> 22.0 s, 8.03 -> 8.23 ms, ten seeds 68.3 -> 24.3 s, 26.64 -> 27.85 ms; configs/hand.toml
#: 85.9 -> 44.8 s, 3.67 -> 3.83 s. The compile saved pays for the slower iterations only after
#: about 250 iterations (the hand) to 4e4 (ten arm4 seeds) and 1e5 or more (one); the configs run
#: tens. An option XLA does not know fails the compilation (tested): should a jaxlib rename or
#: drop this one, every GPU run would stop at its first iteration, and ``run.triton_gemm = true``
#: (no options) is the way round until this entry is mended.
STEP_COMPILER_OPTIONS = {"gpu": {"xla_gpu_enable_triton_gemm": False}}


def step_compiler_options(triton_gemm: bool = False, backend: str | None = None) -> dict:
    """The XLA compile options :func:`seed_batched` gives the iteration on ``backend`` (default:
    jax's): :data:`STEP_COMPILER_OPTIONS`' entry, none with ``triton_gemm`` (XLA's default,
    Triton GEMM fusions on)."""
    import jax

    if triton_gemm:
        return {}
    return dict(STEP_COMPILER_OPTIONS.get(backend or jax.default_backend(), {}))


def compiler_options_of(learner) -> dict:
    """The learner's ``compiler_options`` (:func:`build_learner` sets them; a learner made
    otherwise has none: XLA's defaults)."""
    return dict(getattr(learner, "compiler_options", None) or {})


def build_mesh(cfg: Config):
    """The device mesh of ``run.devices`` (None for one device: no sharding is traced)."""
    import jax

    from kdpp_jax.learner import data_mesh

    visible = len(jax.devices())
    k = visible if cfg.run.devices == 0 else cfg.run.devices
    if k > visible:
        raise ConfigError(f"run.devices = {k} but only {visible} device(s) are visible")
    if k > 1 and cfg.kdpp.num_trajectories % k:
        raise ConfigError(f"kdpp.num_trajectories = {cfg.kdpp.num_trajectories} must be a "
                          f"multiple of the {k} devices it is split over")
    return data_mesh(k) if k > 1 else None


class Interrupted(Exception):
    """Training stopped by SIGINT or SIGTERM (``signum``); ``iteration`` iterations are saved in
    the newest checkpoint."""

    def __init__(self, iteration: int, signum: int = 2):
        super().__init__(iteration)
        self.iteration = iteration
        self.signum = signum


def _write_atomic(path: Path, text: str) -> None:
    from kdpp_jax.checkpoint import write_atomic

    write_atomic(path, lambda f: f.write(text.encode()))


def _truncate_metrics(path: Path, iterations_done: int) -> None:
    """Keeps the metrics lines of iterations ``< iterations_done`` (drops later and partial ones)."""
    if not path.exists():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(row, dict) and isinstance(row.get("iteration"), int) \
                and row["iteration"] < iterations_done:
            keep.append(line + "\n")
    _write_atomic(path, "".join(keep))


def train(cfg: Config, out_dir: Path, label: str | None = "kdpp", quiet: bool = False,
          resume: bool = False, force: bool = False, checkpoint_every: int = 1) -> dict:
    """Runs the configured experiment; returns the summary (also written to ``out_dir``).

    A checkpoint is saved to ``out_dir`` after every ``checkpoint_every`` iterations (1: every
    one, the default; 0: only on a signal), and always at the last iteration (but where the
    seeds of a ``"sequential"`` learner run as sub-runs, which keep none once completed: see
    :func:`_train_seed_by_seed`). Off a CPU they are written in the background, and one due while
    the previous is still being written is skipped
    (:class:`kdpp_jax.checkpoint.CheckpointWriter`). With ``resume``,
    training continues from the newest good checkpoint there
    (:func:`kdpp_jax.checkpoint.load_latest_checkpoint`; a
    config mismatch raises :class:`ConfigError` unless ``force``). SIGINT (Ctrl-C) or SIGTERM (what
    a batch scheduler or ``timeout`` sends at a time limit) stops training after the iteration in
    progress, with its checkpoint saved, by raising :class:`Interrupted`; a second one stops it at
    once (the newest checkpoint on disk stays intact).
    """
    import signal

    stop = []
    last_saved = [0]

    def on_signal(signum, frame):
        if stop:  # a second signal: stop now; the newest checkpoint on disk is intact
            raise KeyboardInterrupt
        stop.append(signum)

    previous = {}
    try:
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, on_signal)
    except ValueError:  # not the main thread
        pass
    try:
        return _train(cfg, out_dir, label, quiet, resume, force, stop, last_saved,
                      checkpoint_every)
    except KeyboardInterrupt:
        raise Interrupted(last_saved[0], stop[0] if stop else signal.SIGINT) from None
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


#: faults of one seed printed as warnings (a run whose solve fails every iteration, e.g. DPP with
#: the paper's RBFs at 100 DOF, would print one line per iteration); summary.json keeps them all
FAULTS_SHOWN = 3


def _train(cfg, out_dir, label, quiet, resume, force, stop, last_saved, checkpoint_every,
           seed_keys=None, final_checkpoint: bool = True, learner=None) -> dict:
    import jax

    from kdpp_jax.baselines import Intractable
    from kdpp_jax.checkpoint import (BACKGROUND, CheckpointWriter, list_checkpoints,
                                     load_latest_checkpoint)

    if learner is None:
        try:
            learner = build_learner(cfg)
        except Intractable as e:
            return _report_intractable(cfg, out_dir, label or out_dir.name, e, resume)
    k = cfg.run.seeds
    sequential = getattr(learner, "seed_batching", "") == "sequential"
    if sequential and seed_keys is None and k > 1:
        return _train_seed_by_seed(cfg, out_dir, label, quiet, resume, force, stop, last_saved,
                                   checkpoint_every, learner)
    if sequential and seed_keys is None and not quiet:  # one seed: its last checkpoint is kept
        _note_factor_checkpoints(label or out_dir.name, learner.config.store_capacity,
                                 cfg.run.x64, "the last one is kept")

    def fresh_state():
        if sequential:
            # built inside one program, so the N x N factor is allocated once, with its seed
            # axis (stacking a state made outside allocates it twice: measured 17.5 GB resident
            # for a 9.7 GB iteration, which the host's 23 GB could not hold beside another job)
            return jax.jit(lambda: stack_states([learner.init()] * k))()
        return stack_states([learner.init()] * k)

    # a resumed N x N factor is read into shapes only (a built template beside the checkpoint's
    # arrays and their device copy held three factors: killed for memory at 20.4 GB resident)
    state = jax.eval_shape(fresh_state) if sequential and resume else fresh_state()
    if seed_keys is None:
        seed_keys = jax.random.split(jax.random.PRNGKey(cfg.run.seed), k)
    config_dict = cfg.to_dict()

    start, success_at, prior_wall = 0, None, 0.0
    final_reward = [None] * k
    test_return = [None] * k
    dict_size = [0] * k
    dict_full = [False] * k
    successes = [False] * k
    reached = [0] * k  # iterations whose test rollout met the criterion at some step
    warned = []
    faults = []
    pieces = []  # the memory of the processes before this one (a resumed run's pieces)
    after_restore = None
    ck = load_latest_checkpoint(out_dir, state, config_dict, force) if resume else None
    if ck is None and sequential and resume:
        state = fresh_state()
    if ck is not None:
        # device bytes in use once the checkpoint's state is on the device (GPU; None elsewhere)
        after_restore = device_bytes_in_use()
        state, start, success_at = ck.state, ck.iteration, ck.success_at
        e = ck.extra
        # a checkpoint written before the pieces were recorded had at least one piece before
        pieces = list(e.get("memory_by_piece", [{"peak_bytes": None, "kind": None}]))
        final_reward, test_return = list(e["final_reward"]), list(e["test_return"])
        dict_size, successes = list(e["dictionary_size"]), list(e["successes"])
        reached = list(e.get("test_reached_iterations", reached))
        dict_full = list(e.get("dictionary_full",
                               [int(x) >= cfg.kdpp.dictionary_capacity for x in dict_size]))
        prior_wall = float(e.get("wall_s", 0.0))
        if e.get("dictionary_full_warned"):
            warned.append(None)
        faults.extend(e.get("numerical_faults", []))
        if int(e.get("devices", 1)) != int(getattr(learner, "devices", 1)):
            raise ConfigError(
                f"--resume: the checkpoint's sample store is laid out for {e.get('devices', 1)} "
                f"device(s), this run uses {getattr(learner, 'devices', 1)}; even --force cannot "
                "change that (resume with the same run.devices)")
        if label is None:
            label = e.get("label")
    if label is None:
        label = out_dir.name
    last_saved[0] = start

    out_dir.mkdir(parents=True, exist_ok=True)
    _write_atomic(out_dir / "config.json", json.dumps(config_dict, indent=2) + "\n")
    if not resume:  # a fresh run in a used directory must not resume from its old checkpoints
        for _, old in list_checkpoints(out_dir):
            old.unlink()
    progress = Progress(cfg.kdpp.max_iterations, label, open(os.devnull, "w") if quiet else sys.stderr)
    if resume:
        _truncate_metrics(out_dir / "metrics.jsonl", start)
    log = open(out_dir / "metrics.jsonl", "a" if resume else "w")
    t_start = time.perf_counter()

    def this_piece():
        m = peak_memory()
        return {"peak_bytes": m["peak_memory_bytes"], "kind": m["peak_memory_kind"],
                "after_restore_bytes": after_restore}

    def on_iteration(t, metrics, active, wall):
        for i in np.flatnonzero(active):
            row = {name: _jsonable(v[i]) for name, v in metrics.items()}
            row.update(seed=int(i), wall_s=wall)
            log.write(json.dumps(row) + "\n")
            final_reward[i], dict_size[i] = row["final_reward"], row["dictionary_size"]
            dict_full[i] = bool(row["dictionary_full"])
            test_return[i] = row["test_return"]
            successes[i] = successes[i] or row["success"]
            reached[i] += bool(row.get("test_reached", False))
        log.flush()
        for i in np.flatnonzero(active):
            bad = [q for q, flag in (("DPP targets", "targets_finite"), ("solve", "solve_ok"))
                   if not bool(metrics[flag][i])]
            for q in bad:
                faults.append({"seed": int(i), "iteration": int(t), "quantity": q})
                shown = sum(f["seed"] == int(i) for f in faults)
                if shown <= FAULTS_SHOWN:
                    print(f"{label}: warning: seed {i}, iteration {t}: non-finite {q}; the "
                          "previous alpha was kept", file=sys.stderr)
                if shown == FAULTS_SHOWN:
                    print(f"{label}: warning: seed {i}: further faults are not shown (all are in "
                          "summary.json, numerical_faults)", file=sys.stderr)
        if np.any(metrics["dictionary_full"]) and not warned:
            warned.append(t)
            print(f"{label}: warning: the dictionary reached its capacity "
                  f"({cfg.kdpp.dictionary_capacity}) at iteration {t + 1}; the run continues "
                  "without adding points (see dictionary_rejected_full in metrics.jsonl)",
                  file=sys.stderr)
        rewards = [r for r in final_reward if r is not None] or [float("nan")]
        returns = [r for r in test_return if r is not None] or [float("nan")]
        progress.update(
            t + 1,
            f"success {sum(successes)}/{k} test return median {np.median(returns):.4g} "
            f"final reward median {np.median(rewards):.3g} best {np.max(rewards):.3g} "
            f"dict {int(np.mean(dict_size))} "
            f"samples {int(metrics['samples'].max())} {wall:.2f}s/it",
        )

    def after_iteration(t, state, success_at):
        done = t + 1 == cfg.kdpp.max_iterations or all(x is not None for x in success_at)
        due = checkpoint_every > 0 and (t + 1) % checkpoint_every == 0
        if not (due or (done and final_checkpoint) or stop):
            return
        extra = {
            "final_reward": final_reward, "test_return": test_return,
            "dictionary_size": [int(x) for x in dict_size],
            "dictionary_full": [bool(x) for x in dict_full],
            "successes": [bool(x) for x in successes],
            "test_reached_iterations": [int(x) for x in reached],
            "wall_s": prior_wall + time.perf_counter() - t_start,
            "dictionary_full_warned": bool(warned), "label": label, "numerical_faults": faults,
            "memory_by_piece": pieces + [this_piece()],
            # the sample store's block layout depends on the device count (see Learner)
            "devices": int(getattr(learner, "devices", 1)),
        }
        # a checkpoint due mid-run is skipped while the one before is still being written; the
        # last one is on disk before the run reports it (the wait below) or stops
        writer.save(out_dir, state, t + 1, success_at, extra, config_dict,
                    skip_if_busy=not (done or stop))
        if stop:
            writer.wait()
            raise Interrupted(t + 1, stop[0])

    # off a CPU the packing and writing of a checkpoint overlap the next iterations (README,
    # "Checkpoints"); a sequential learner's N x N state is written where it is, with no copy
    writer = CheckpointWriter(BACKGROUND.get(jax.default_backend(), True) and not sequential,
                              on_saved=lambda t: last_saved.__setitem__(0, t))

    # the DPP/LSPI duals are N x N per seed: check the compiled program fits before running it
    memory_limit = device_memory_bytes() if cfg.algo.name in ("dpp", "lspi") else None
    try:
        if stop:  # Ctrl-C during compilation or loading
            raise Interrupted(start, stop[0])
        def run():
            return run_batched(learner, state, seed_keys, cfg.kdpp.max_iterations, on_iteration,
                               start_iteration=start, success_at=success_at,
                               after_iteration=after_iteration, memory_limit=memory_limit)

        try:
            state, success_at = run()
        except DoesNotFit as e:  # nothing ran; LSPI's "auto" can drop its state-kernel matrix
            fallback = getattr(learner, "fall_back_to_streaming", None)
            if fallback is None or not fallback():
                raise
            print(f"{label}: note: with the state-kernel matrix {e}; streaming the kernel "
                  f"instead (algo.state_gram = 'auto'; 'stream' asks for it)")
            state, success_at = run()
    except KeyboardInterrupt:  # a second signal: stop at once (a write in progress is left
        writer.abandon()       # unfinished; the newest whole checkpoint on disk stays)
        raise
    except DoesNotFit as e:
        n = learner.config.store_capacity
        f = int(getattr(learner, "feature_count", 0))
        return _report_intractable(cfg, out_dir, label, Intractable(
            f"{cfg.algo.name}: the dual system over {n} stored samples fits algo.max_dual_gb = "
            f"{cfg.algo.max_dual_gb:g} GB by its estimate, but {e}", f,
            f * f * learner.dtype.itemsize, n, e.need), resume)
    except BaseException:  # a fault mid-run: a write in progress finishes; the fault is reported
        writer.wait(quiet=True)
        raise
    finally:
        try:
            writer.wait()
        finally:
            log.close()
            progress.close()
    wall_s = prior_wall + time.perf_counter() - t_start
    # the counters only: a DPP state with a kept factor holds N x N per seed
    final = jax.device_get(state._replace(**{f: None for f in state._fields if f not in (
        "iteration", "rejected_full", "dropped_samples")}))
    iterations_run = int(np.max(final.iteration))
    summary = {
        "config": label,
        "env": cfg.env_name,
        "algo": cfg.algo.name,
        "status": "completed",
        "feature_count": int(getattr(learner, "feature_count", cfg.kdpp.dictionary_capacity)),
        "seeds": k,
        "success_rate": sum(s is not None for s in success_at) / k,
        "iterations_to_success": success_at,
        "final_reward": final_reward,
        "test_return": test_return,
        # per seed: iterations whose greedy test rollout met the criterion at some step; a seed
        # that never succeeded but has some reached the goal and did not stay (see README)
        "test_reached_iterations": [int(x) for x in reached],
        "reached_not_held": sum(1 for r, ok in zip(reached, successes) if r and not ok),
        # per seed, from its last metrics (every learner reports these; see kdpp_jax.baselines)
        "dictionary_size": [int(x) for x in dict_size],
        "iterations_run": iterations_run,
        "wall_s": wall_s,
        "wall_s_per_iteration": wall_s / iterations_run,
        "dictionary_full": [bool(x) for x in dict_full],
        "dictionary_rejected_full": [int(x) for x in final.rejected_full],
        "samples_dropped": [int(x) for x in final.dropped_samples],
        "numerical_faults": faults,
        "device": device_description(),
        # the XLA options the iteration was compiled with (STEP_COMPILER_OPTIONS; none on a CPU)
        "compiler_options": compiler_options_of(learner),
        **run_peak_memory(pieces + [this_piece()]),
    }
    _write_atomic(out_dir / "summary.json", json.dumps(summary, indent=2) + "\n")
    return summary


#: summary keys holding one entry per seed, concatenated over the sub-runs of
#: :func:`_train_seed_by_seed`
PER_SEED_KEYS = ("iterations_to_success", "final_reward", "test_return", "test_reached_iterations",
                 "dictionary_size", "dictionary_full", "dictionary_rejected_full",
                 "samples_dropped")


def _train_seed_by_seed(cfg, out_dir, label, quiet, resume, force, stop, last_saved,
                        checkpoint_every, learner) -> dict:
    """The seeds of a learner whose ``seed_batching`` is ``"sequential"`` (DPP with
    ``algo.incremental_factor``: an N x N factor in each seed's state), one after another, each a
    one-seed run in ``out_dir/seed-XX`` with the key it has in the batched run
    (``split(PRNGKey(run.seed), seeds)[b]``), so only one seed's state is ever held. Then
    ``out_dir`` gets what a batched run writes: ``metrics.jsonl`` (every sub-run's lines, with
    their seed) and ``summary.json`` (the per-seed lists concatenated; ``wall_s`` the sum,
    ``wall_s_per_iteration`` over the most iterations any seed ran, as for the batched run).

    ``resume`` skips the sub-runs whose summary says completed (their config must be this one's
    as a checkpoint's must, unless ``force``) and resumes the first unfinished one from its
    checkpoint; a fresh run first removes every ``seed-XX`` directory of an older one. A completed
    sub-run keeps no checkpoint (N x N per seed; its summary suffices): ``--checkpoint-every``
    ones serve only while it runs."""
    import dataclasses
    import shutil

    import jax

    from kdpp_jax.checkpoint import list_checkpoints

    k = cfg.run.seeds
    capacity = learner.config.store_capacity
    if checkpoint_every > 0 and not quiet:
        _note_factor_checkpoints(label or out_dir.name, capacity, cfg.run.x64,
                                 "--checkpoint-every 0 saves one only on a signal")
    keys = jax.random.split(jax.random.PRNGKey(cfg.run.seed), k)
    one = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, seeds=1))
    one_dict = json.loads(json.dumps(one.to_dict()))
    label = label or out_dir.name
    sub_dirs = [out_dir / f"seed-{b:02d}" for b in range(k)]
    # every completed sub-run's config checked before anything is written
    done = [_completed_sub_run(d, one_dict, force) if resume else None for d in sub_dirs]
    out_dir.mkdir(parents=True, exist_ok=True)
    _write_atomic(out_dir / "config.json", json.dumps(cfg.to_dict(), indent=2) + "\n")
    if not resume:  # nothing of an older run's sub-runs (summaries, checkpoints) may pass for
        for old in out_dir.glob("seed-[0-9][0-9]*"):  # this run's on a later --resume
            if old.is_dir():
                shutil.rmtree(old)
    subs, rows = [], []
    for b, (sub_dir, sub) in enumerate(zip(sub_dirs, done)):
        if sub is None:
            (sub_dir / "summary.json").unlink(missing_ok=True)  # until this one completes
            sub = _train(one, sub_dir, f"{label} seed {b + 1}/{k}", quiet, resume, force, stop,
                         last_saved, checkpoint_every, seed_keys=keys[b:b + 1],
                         final_checkpoint=False, learner=learner)  # one compilation for all
            if sub.get("status") != "completed":  # intractable (on this device): the run
                return _report_intractable_from(cfg, out_dir, label, sub)  # stops there
            for _, old in list_checkpoints(sub_dir):  # N x N per seed; the summary suffices
                old.unlink()
        subs.append(sub)
        for line in (sub_dir / "metrics.jsonl").read_text().splitlines():
            row = json.loads(line)
            row["seed"] = b
            rows.append(json.dumps(row))
    _write_atomic(out_dir / "metrics.jsonl", "".join(r + "\n" for r in rows))
    summary = dict(subs[0], config=label, seeds=k)
    for key in PER_SEED_KEYS:
        summary[key] = [x for sub in subs for x in sub[key]]
    summary["success_rate"] = sum(s is not None for s in summary["iterations_to_success"]) / k
    summary["reached_not_held"] = sum(sub["reached_not_held"] for sub in subs)
    summary["iterations_run"] = max(sub["iterations_run"] for sub in subs)
    summary["wall_s"] = sum(sub["wall_s"] for sub in subs)
    summary["wall_s_per_iteration"] = summary["wall_s"] / summary["iterations_run"]
    summary["numerical_faults"] = [dict(f, seed=b) for b, sub in enumerate(subs)
                                   for f in sub["numerical_faults"]]
    summary["peak_memory_bytes"] = max(sub["peak_memory_bytes"] for sub in subs)
    summary["memory_by_piece"] = [dict(p, seed=b) for b, sub in enumerate(subs)
                                  for p in sub.get("memory_by_piece", [])]
    summary["seeds_run"] = "one after another, each a sub-run in seed-XX/"
    _write_atomic(out_dir / "summary.json", json.dumps(summary, indent=2) + "\n")
    return summary


def _note_factor_checkpoints(label: str, capacity: int, x64: bool, what: str) -> None:
    size = capacity * capacity * (8 if x64 else 4)
    print(f"{label}: note: each checkpoint holds the seed's N x N factor ({size / 1e9:.2g} GB); "
          f"{what}", file=sys.stderr)


def _completed_sub_run(sub_dir: Path, config_dict: dict, force: bool) -> dict | None:
    """The summary of a completed sub-run of :func:`_train_seed_by_seed` in ``sub_dir``, or None;
    a completed one with another config raises :class:`ConfigError` unless ``force``."""
    from kdpp_jax.checkpoint import config_difference
    try:
        summary = json.loads((sub_dir / "summary.json").read_text())
        saved = json.loads((sub_dir / "config.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if summary.get("status") != "completed":
        return None
    # as a checkpoint's config is checked: a key added to the code since, at its default, is
    # no difference
    key = config_difference(saved, config_dict)
    if key is not None and not force:
        raise ConfigError(f"--resume: {sub_dir} was run with another config ({key} differs; "
                          "--force reuses it)")
    return summary


def _report_intractable_from(cfg: Config, out_dir: Path, label: str, sub: dict) -> dict:
    """A sub-run's intractable summary as the whole run's (seeds and label set)."""
    summary = dict(sub, config=label, seeds=cfg.run.seeds)
    _write_atomic(out_dir / "summary.json", json.dumps(summary, indent=2) + "\n")
    return summary


def _memory_stats() -> dict:
    import jax

    try:
        return jax.devices()[0].memory_stats() or {}
    except Exception:  # backends without memory statistics
        return {}


def device_bytes_in_use() -> int | None:
    """The device's bytes in use now where the backend reports them (GPU), else None."""
    stats = _memory_stats()
    return int(stats["bytes_in_use"]) if "bytes_in_use" in stats else None


def run_peak_memory(pieces) -> dict:
    """The summary's memory keys for a run made of ``pieces`` (one per process, the last this
    one's: ``{"peak_bytes", "kind", "after_restore_bytes"}``): ``peak_memory_bytes`` the largest
    peak among the pieces measured the way this one is (a piece from a checkpoint written before
    pieces were recorded counts as unknown), ``peak_memory_kind``, and ``memory_by_piece``."""
    kind = pieces[-1]["kind"]
    peak = max(p["peak_bytes"] for p in pieces if p.get("kind") == kind)
    return {"peak_memory_bytes": peak, "peak_memory_kind": kind, "memory_by_piece": pieces}


def peak_memory() -> dict:
    """``peak_memory_bytes`` of this process so far: the device's peak bytes in use where the
    backend reports it (GPU; ``peak_memory_kind = "device"``), else the process's maximum resident
    set size (``"host_rss"``)."""
    import resource

    stats = _memory_stats()
    if "peak_bytes_in_use" in stats:
        return {"peak_memory_bytes": int(stats["peak_bytes_in_use"]), "peak_memory_kind": "device"}
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux, bytes on macOS
    return {"peak_memory_bytes": int(rss if sys.platform == "darwin" else rss * 1024),
            "peak_memory_kind": "host_rss"}


def _report_intractable(cfg: Config, out_dir: Path, label: str, error, resume: bool) -> dict:
    """Writes config.json and a summary with ``status = "intractable"`` and the reason (no metrics
    and no checkpoints: nothing ran); returns the summary."""
    from kdpp_jax.checkpoint import list_checkpoints

    out_dir.mkdir(parents=True, exist_ok=True)
    _write_atomic(out_dir / "config.json", json.dumps(cfg.to_dict(), indent=2) + "\n")
    if not resume:  # nothing of an older run in this directory may pass for this one's
        for _, old in list_checkpoints(out_dir):
            old.unlink()
        (out_dir / "metrics.jsonl").unlink(missing_ok=True)
    summary = {
        "config": label,
        "env": cfg.env_name,
        "algo": cfg.algo.name,
        "status": "intractable",
        "reason": str(error),
        "feature_count": int(error.feature_count),
        "primal_bytes": int(error.primal_bytes),
        "dual_size": int(error.dual_size),
        "dual_bytes": int(error.dual_bytes),
        "seeds": cfg.run.seeds,
        "device": device_description(),
    }
    _write_atomic(out_dir / "summary.json", json.dumps(summary, indent=2) + "\n")
    return summary


def default_compile_cache(environ=None) -> Path:
    """Where ``kdpp-train`` keeps JAX's persistent compilation cache by default:
    ``$XDG_CACHE_HOME/kdpp-jax/xla``, else ``~/.cache/kdpp-jax/xla``."""
    environ = os.environ if environ is None else environ
    base = environ.get("XDG_CACHE_HOME") or str(Path("~/.cache").expanduser())
    return Path(base) / "kdpp-jax" / "xla"


def compile_cache_dir(flag: str | None, off: bool, environ=None) -> str | None:
    """The compilation cache ``kdpp-train`` uses: none with ``--no-compile-cache``, else the
    ``--compile-cache`` directory, else ``JAX_COMPILATION_CACHE_DIR`` if set, else
    :func:`default_compile_cache`.

    Why on by default: most of a short run's wall time is the first iteration's compilation,
    the same program every time a config is run again (other seeds, another output directory):
    ``configs/arm4.toml`` for 2 iterations took 21.6 s from a cold cache and 9.5 s from a warm
    one on the 2-core AMD EPYC; ten arm4 seeds' first iteration 101.7 s cold and 11.5 s warm on an
    H200 (docs/performance.md, "The compilation cache"). The cache key is the compiled program,
    its backend and flags, so a cached program is the one that would have been compiled."""
    environ = os.environ if environ is None else environ
    if off:
        return None
    if flag:
        return str(Path(flag).expanduser())
    return environ.get("JAX_COMPILATION_CACHE_DIR") or str(default_compile_cache(environ))


def use_compile_cache(path: str | None) -> str | None:
    """Points JAX's persistent compilation cache at ``path`` (None: off) before anything
    compiles; a directory that cannot be made turns it off with a warning (the run goes on,
    compiling as without a cache). Returns the directory in use, or None."""
    import warnings

    import jax

    if path is not None:
        try:
            Path(path).mkdir(parents=True, exist_ok=True)
        except OSError as e:
            warnings.warn(f"compilation cache {path!r} cannot be made ({e.strerror}); "
                          "compiling without one", RuntimeWarning, stacklevel=2)
            path = None
    if path is None:
        jax.config.update("jax_enable_compilation_cache", False)
        return None
    jax.config.update("jax_enable_compilation_cache", True)
    jax.config.update("jax_compilation_cache_dir", path)
    return path


def parse_args(argv):
    p = argparse.ArgumentParser(prog="kdpp-train", description="Train KDPP from a TOML config.")
    p.add_argument("config", nargs="?",
                   help="TOML config file (see configs/); optional with --resume (DIR/config.json)")
    p.add_argument("--seeds", type=int, help="number of independent seeds (overrides run.seeds)")
    p.add_argument("--out", help="output directory (default runs/<config name>)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a config value; repeatable")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--resume", metavar="DIR",
                   help="continue the run in DIR from its newest good checkpoint")
    p.add_argument("--force", action="store_true",
                   help="with --resume: accept a checkpoint written with another config")
    p.add_argument("--checkpoint-every", type=int, default=1, metavar="N",
                   help="save the full learner state every N iterations (default 1; 0: only at "
                        "the end and on Ctrl-C; off a CPU in the background, skipping one due "
                        "while the previous is still being written)")
    p.add_argument("--compile-cache", metavar="DIR",
                   help="JAX's persistent compilation cache, so that running a config again "
                        "skips most of the first iteration's compilation (default: "
                        "$JAX_COMPILATION_CACHE_DIR, else ~/.cache/kdpp-jax/xla)")
    p.add_argument("--no-compile-cache", action="store_true",
                   help="compile without a persistent cache")
    args = p.parse_args(argv)
    if args.compile_cache and args.no_compile_cache:
        p.error("--compile-cache and --no-compile-cache exclude each other")
    if args.config is None and args.resume is None:
        p.error("the following arguments are required: config (or --resume DIR)")
    if args.resume is not None and args.out is not None and Path(args.out) != Path(args.resume):
        p.error("--out and --resume name different directories")
    if args.force and args.resume is None:
        p.error("--force needs --resume")
    return args


def _config_from_run_dir(run_dir: Path, overrides) -> Config:
    path = run_dir / "config.json"
    if not path.is_file():
        raise ConfigError(f"--resume {str(run_dir)!r}: no config.json there")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: malformed JSON: {e}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: not a config")
    for text in overrides:
        section, key, value = parse_override(text)
        if section not in data and section != "algo":  # [algo] is absent from older run dirs
            raise ConfigError(f"unknown section [{section}] in --set {text!r}")
        data.setdefault(section, {})[key] = value
    return config_from_dict(data)


def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    use_compile_cache(compile_cache_dir(args.compile_cache, args.no_compile_cache))
    overrides = list(args.set)
    if args.seeds is not None:
        overrides.append(f"run.seeds={args.seeds}")
    resume = args.resume is not None
    label = Path(args.config).stem if args.config else None
    if resume:
        out = Path(args.resume)
    else:
        out = Path(args.out) if args.out else Path("runs") / label
    try:
        if args.checkpoint_every < 0:
            raise ConfigError(f"--checkpoint-every must be >= 0, got {args.checkpoint_every}")
        if resume and not out.is_dir():
            raise ConfigError(f"--resume {str(out)!r} is not a directory")
        cfg = load_config(args.config, overrides) if args.config else _config_from_run_dir(out, overrides)
        build_env(cfg)  # fail fast on constructor errors, before any compilation
        if out.exists() and not out.is_dir():
            raise ConfigError(f"--out {str(out)!r} exists and is not a directory")
        try:
            out.mkdir(parents=True, exist_ok=True)
            probe = out / ".write-test"
            probe.write_text("")
            probe.unlink()
        except OSError as e:
            raise ConfigError(f"--out {str(out)!r} is not writable: {e.strerror}") from None
        summary = train(cfg, out, label, quiet=args.quiet, resume=resume, force=args.force,
                        checkpoint_every=args.checkpoint_every)
    except ConfigError as e:
        print(f"kdpp-train: error: {e}", file=sys.stderr)
        return 2
    except Interrupted as e:
        print(f"kdpp-train: interrupted at iteration {e.iteration}; resume with: "
              f"kdpp-train --resume {out}", file=sys.stderr, flush=True)
        return 128 + int(e.signum)
    label = summary["config"]
    if summary.get("status") == "intractable":
        print(f"{label}: intractable: {summary['reason']}")
        return 0
    its = [s for s in summary["iterations_to_success"] if s is not None]
    print(
        f"{label}: success {len(its)}/{summary['seeds']}"
        + (f", iterations to success mean {np.mean(its):.1f} (min {min(its)}, max {max(its)})" if its else "")
        + (f"; {summary['reached_not_held']} of the others reached the goal in a test rollout "
           "but did not stay" if summary.get("reached_not_held") else "")
        + f", dictionary size mean {np.mean(summary['dictionary_size']):.0f}"
        + f", {summary['wall_s']:.1f} s ({summary['wall_s_per_iteration']:.2f} s/iteration) on "
        + summary["device"]
        + f"; results in {out}/"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
