"""Environment throughput (part 3 of the benchmark suite): the planar arm, the MJX hand, C MuJoCo.

    python scripts/bench_envs.py [--quick] [--json OUT] [--arm-dofs 4,10,20,100]
        [--arm-batches 1,64,...] [--hand-batches 10,64,...] [--steps 50] [--hand-actions 4]
        [--repeats R] [--row-budget S] [--threads N] [--seed 0] [--no-arm] [--no-hand]

Prints a table (the device at the top) and writes the rows as JSON (default
``runs/bench/envs.json``).  The suite's driver imports this module and calls :func:`run`, which
takes an argparse namespace (only the attributes named like :class:`Options` fields are read)
and/or keyword arguments, and returns the rows: one dict per measured size.

Benchmarks (``row["bench"]``)
-----------------------------
``arm``
    :class:`envs.arm.PlanarArm` (pure JAX, float32) at every DOF x batch.  One jitted program:
    a single ``jax.random.randint`` draws the whole ``(T, batch)`` block of uniformly random action
    indices, then ``jax.lax.scan`` runs T steps of the ``jax.vmap``-ed ``env.step`` from the reset
    state, summing the rewards (so the forward kinematics of every step stays live).  The action
    set is the env's default: the 3^N product at 4 DOF, one joint per step ("single") from 10 on.
    ``steps_per_s`` = batch x T / wall time, the random draws included.
``hand_mjx``
    :class:`envs.hand.PamHand` in MJX at every hand batch: a jitted, vmapped ``jax.lax.scan`` of
    ``env.step`` over ``hand_actions`` actions (each action is 50 physics steps of 5 ms, themselves
    scanned inside ``env.step``) from ``env.reset``, returning the final qpos, observation and cap
    displacement.  ``steps_per_s`` counts physics steps (batch x actions x 50 / wall time),
    ``action_steps_per_s`` env steps.  dtype: ``PamHand``'s default, float32, on every platform
    (the constructor's ``dtype="float32"``; ``configs/hand.toml`` sets none, and with the learner's
    x64 on the env still casts its model and data to float32); the row records the dtype of the
    final qpos.
``hand_c``
    The same ``mujoco.MjModel`` (``env.mj_model``, of which ``env.mjx_model`` is the float32
    device copy) in C MuJoCo (float64) through ``mujoco.rollout.Rollout``, at the same batch sizes
    with ``threads`` worker threads (default ``os.cpu_count()``, capped at the CPUs this process
    may run on), plus one single-thread row (on the calling thread) at batch
    ``min(64, largest hand batch)`` (per-core throughput hardly depends on the batch).
    ``hand_mjx`` rows carry ``mjx_over_c``, their physics steps/s over the all-threads C figure
    at the same batch.

Matching the two hands
----------------------
The MJX hand keeps no physical state outside ``mjx.Data``: an action sets ``data.ctrl`` to
``fill_rate x`` its valve commands for its 50 physics steps, and the muscle pressures are the
actuators' activations, integrated by MuJoCo itself (``dyntype="integrator"``, clamped to
``actrange``).  So the C rollouts get exactly the same inputs: the per-physics-step control
``env.ctrl(action)`` repeated 50 times per action, ``(batch, actions x 50, nu)``; the initial state
``mj_getState(..., mjSTATE_FULLPHYSICS)`` of ``env.mj_init_data``, the settled state from which
``PamHand`` builds its initial ``mjx.Data``; and its ``qacc_warmstart`` as the initial warm start.
(The rollout API's final state equals ``env.mujoco_rollout``, C ``mj_step`` in a Python loop,
bit for bit.)  The action sequences are drawn on the host (numpy ``default_rng(seed)``) and given
to both: trajectory 0 follows :func:`envs.hand.unscrew_script` (grip, twist, twist, release, ...,
so that at least one trajectory presses on and turns the cap), the others are uniform over the
625 actions.  Each ``hand_mjx`` row records ``qpos_err_vs_c``, the largest absolute difference
(rad) between the MJX and C final qpos over the batch.  What the two sides do differently: float32
against float64 arithmetic, and ``env.step`` also computes the cap marker's kinematics and the
observation once per action (the learner's env step), while the C side writes the state after
every physics step into a preallocated output array.  The C controls are built before the clock
starts (input preparation), the MJX side looks them up inside the program.

Timing
------
Each JAX program is compiled ahead of time (``jit(...).lower(...).compile()``: ``compile_s``), run
once untimed (``warmup_s``), then timed ``repeats`` times with ``block_until_ready``; ``wall_s`` is
the median.  The number of timed calls shrinks to ``row_budget_s / warmup_s`` so that big sizes
stay within a few seconds a row; where the warm-up alone took longer than ``row_budget_s``, it is
the one measured call (``repeats`` = 1, ``wall_s`` = ``warmup_s``; compilation is already out of
it).  The C rows are timed the same way (``compile_s`` is None for them).  Defaults: full run 5
repeats and 2 s a row, ``--quick`` 3 and 0.3 s with smaller size lists (arm batches without 2^20,
hand batches 10 and 64).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a plain script from a checkout
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

ARM_DOFS = (4, 10, 20, 100)
ARM_BATCHES = (1, 64, 1024, 16384, 65536, 2**20)
ARM_BATCHES_QUICK = (1, 64, 1024, 16384, 65536)
HAND_BATCHES = (10, 64, 256, 1024, 4096)
HAND_BATCHES_QUICK = (10, 64)
#: batch of the single-thread C MuJoCo row (or the largest hand batch if smaller).
SINGLE_THREAD_BATCH = 64
DEFAULT_JSON = ROOT / "runs" / "bench" / "envs.json"


@dataclasses.dataclass(frozen=True)
class Options:
    """What to measure; ``None`` fields take the quick or full default in :func:`make_options`."""

    quick: bool = False
    arm_dofs: tuple[int, ...] = ARM_DOFS
    arm_batches: tuple[int, ...] | None = None
    hand_batches: tuple[int, ...] | None = None
    #: arm steps per rollout (T).
    steps: int = 50
    #: hand actions per rollout (each 50 physics steps).
    hand_actions: int = 4
    repeats: int | None = None
    row_budget_s: float | None = None
    #: C MuJoCo worker threads; None: os.cpu_count() capped at the usable CPUs.
    threads: int | None = None
    seed: int = 0
    arm: bool = True
    hand: bool = True
    #: one line per finished row on stderr.
    progress: bool = True


_FIELDS = {f.name for f in dataclasses.fields(Options)}


def usable_cpus() -> int:
    """``os.cpu_count()``, capped at the CPUs this process may run on (its affinity set)."""
    n = os.cpu_count() or 1
    if hasattr(os, "sched_getaffinity"):
        n = min(n, len(os.sched_getaffinity(0)))
    return n


def make_options(args=None, /, **overrides) -> Options:
    """Options from an argparse namespace (unknown attributes ignored, ``None`` = default) and
    keyword overrides (unknown names are an error); lists become tuples, defaults follow
    ``quick``."""
    values = {}
    if args is not None:
        source = vars(args) if hasattr(args, "__dict__") else dict(args)
        values.update({k: v for k, v in source.items() if k in _FIELDS and v is not None})
    unknown = sorted(set(overrides) - _FIELDS)
    if unknown:
        raise TypeError(f"unknown bench_envs option(s) {unknown}; known: {sorted(_FIELDS)}")
    values.update({k: v for k, v in overrides.items() if v is not None})
    quick = bool(values.get("quick", False))
    defaults = {
        "arm_batches": ARM_BATCHES_QUICK if quick else ARM_BATCHES,
        "hand_batches": HAND_BATCHES_QUICK if quick else HAND_BATCHES,
        "repeats": 3 if quick else 5,
        "row_budget_s": 0.3 if quick else 2.0,
        "threads": usable_cpus(),
    }
    for k, v in defaults.items():
        values.setdefault(k, v)
    for k in ("arm_dofs", "arm_batches", "hand_batches"):
        if k in values:
            values[k] = tuple(int(x) for x in values[k])
            if not values[k] or min(values[k]) < 1:
                raise ValueError(f"{k} must be positive integers, got {values[k]}")
    for k in ("steps", "hand_actions", "repeats", "threads"):
        if k in values and int(values[k]) < 1:
            raise ValueError(f"{k} must be >= 1, got {values[k]}")
    if float(values["row_budget_s"]) < 0:
        raise ValueError(f"row_budget_s must be >= 0, got {values['row_budget_s']}")
    return Options(**values)


# ------------------------------------------------------------------------------------------------
# descriptions


def host_cpu() -> str:
    """The host's CPU model and usable core count, e.g. ``"Intel(R) Xeon(R) ... (16 cores)"``."""
    from kdpp_jax.train import cpu_model

    return f"{cpu_model()} ({usable_cpus()} cores)"


def device() -> str:
    from kdpp_jax.train import device_description

    return device_description()


# ------------------------------------------------------------------------------------------------
# timing


def time_calls(call, repeats: int, budget_s: float):
    """Runs ``call(i)`` (which must block until its result is ready) once as a warm-up, then
    ``min(repeats, budget_s / warm-up time)`` times.  When the warm-up alone took more than
    ``budget_s`` (a call of seconds, where first-call costs are negligible) it is the only call
    and the measurement.

    Returns:
      ``(warmup_s, walls, last_output)``: the warm-up's seconds, the measured calls' seconds.
    """
    t0 = time.perf_counter()
    out = call(0)
    warmup = time.perf_counter() - t0
    n = min(int(repeats), int(budget_s / max(warmup, 1e-9)))
    if n < 1:
        return warmup, [warmup], out
    walls = []
    for i in range(n):
        t0 = time.perf_counter()
        out = call(i + 1)
        walls.append(time.perf_counter() - t0)
    return warmup, walls, out


def compile_program(fn, *arg_specs):
    """``(compiled, compile_s)``: ``jax.jit(fn)`` lowered for ``arg_specs`` and compiled."""
    import jax

    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*arg_specs).compile()
    return compiled, time.perf_counter() - t0


# ------------------------------------------------------------------------------------------------
# arm


def arm_rollout_program(env, batch: int, steps: int):
    """``key -> (final obs (batch, N), returns (batch,))``: ``steps`` uniformly random actions
    (one ``randint`` for the whole ``(steps, batch)`` block) through the vmapped ``env.step``."""
    import jax
    import jax.numpy as jnp

    step = jax.vmap(env.step)

    def program(key):
        actions = jax.random.randint(key, (steps, batch), 0, env.num_actions, jnp.int32)  # (T, B)
        s0 = env.reset(key)
        s0 = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (batch, *x.shape)), s0)

        def body(carry, a_t):
            s, ret = carry
            s = step(s, a_t)
            return (s, ret + s.reward), None

        (s, ret), _ = jax.lax.scan(body, (s0, jnp.zeros((batch,), s0.reward.dtype)), actions)
        return s.obs, ret

    return program


def bench_arm(opts: Options, log) -> list[dict]:
    import jax

    from envs.arm import PlanarArm

    rows, dev = [], device()
    keys = [jax.random.PRNGKey(i) for i in range(opts.repeats + 1)]
    key_spec = jax.ShapeDtypeStruct(keys[0].shape, keys[0].dtype)
    for dof in opts.arm_dofs:
        env = PlanarArm(dof)
        for batch in opts.arm_batches:
            program = arm_rollout_program(env, batch, opts.steps)
            compiled, compile_s = compile_program(program, key_spec)
            warmup, walls, out = time_calls(
                lambda i, c=compiled: jax.block_until_ready(c(keys[i])),
                opts.repeats,
                opts.row_budget_s,
            )
            wall = statistics.median(walls)
            row = {
                "bench": "arm",
                "dof": dof,
                "batch": batch,
                "steps": opts.steps,
                "action_set": env.action_set,
                "num_actions": env.num_actions,
                "steps_per_s": batch * opts.steps / wall,
                "compile_s": compile_s,
                "warmup_s": warmup,
                "wall_s": wall,
                "repeats": len(walls),
                "device": dev,
                "dtype": str(out[0].dtype),
            }
            rows.append(row)
            log(row)
    return rows


# ------------------------------------------------------------------------------------------------
# hand: MJX


@functools.lru_cache(maxsize=None)
def hand_env():
    """The benchmarked hand, ``PamHand()`` with its defaults (float32), built once per process."""
    from envs.hand import PamHand

    return PamHand()


def hand_actions(batch: int, num_actions: int, seed: int = 0) -> np.ndarray:
    """``(batch, num_actions)`` int32 action indices: trajectory 0 follows
    :func:`envs.hand.unscrew_script` (it grips and turns the cap), the others are uniform over the
    625 actions, from ``numpy.random.default_rng(seed)``."""
    from envs.hand import NUM_ACTIONS, unscrew_script

    rng = np.random.default_rng(seed)
    actions = rng.integers(0, NUM_ACTIONS, (batch, num_actions)).astype(np.int32)
    actions[0] = unscrew_script(math.ceil(num_actions / 6))[:num_actions]
    return actions


def hand_rollout_program(env):
    """``actions (B, A) int32 -> (final qpos (B, nq), final obs (B, 24), displacement (B,))``:
    the vmapped scan of ``env.step`` over each row of actions from ``env.reset``."""
    import jax

    def rollout(actions):  # (A,)
        s0 = env.reset(jax.random.PRNGKey(0))  # the fixed initial state (no pressure noise)
        s, _ = jax.lax.scan(lambda s, a: (env.step(s, a), None), s0, actions)
        return s.pipeline_state.data.qpos, s.obs, s.metrics["displacement"]

    return jax.vmap(rollout)


@functools.lru_cache(maxsize=None)
def compiled_hand_rollout(batch: int, num_actions: int):
    """``(compiled, compile_s)`` of :func:`hand_rollout_program` for ``(batch, num_actions)``
    actions, compiled once per process (the tests reuse the benchmark's executable)."""
    import jax

    spec = jax.ShapeDtypeStruct((batch, num_actions), np.int32)
    return compile_program(hand_rollout_program(hand_env()), spec)


def mjx_final_qpos(actions) -> np.ndarray:
    """``(B, nq)`` final qpos of the MJX hand after the ``(B, A)`` action indices."""
    import jax

    actions = np.asarray(actions, np.int32)
    compiled, _ = compiled_hand_rollout(*actions.shape)
    return np.asarray(jax.block_until_ready(compiled(actions))[0])


# ------------------------------------------------------------------------------------------------
# hand: C MuJoCo


class CHandRollout:
    """Open-loop C MuJoCo rollouts of the hand's ``mj_model`` from the env's initial state, the
    same controls as the MJX hand (see the module docstring), through ``mujoco.rollout``.

    Args:
      env: the :class:`envs.hand.PamHand`.
      threads: worker threads of the rollout pool; 1 runs on the calling thread (no pool).
    """

    def __init__(self, env, threads: int):
        import mujoco
        from mujoco import rollout

        self.env, self.threads = env, int(threads)
        self.model = m = env.mj_model
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self.initial_state = np.empty(mujoco.mj_stateSize(m, spec))  # (nstate,)
        mujoco.mj_getState(m, env.mj_init_data, self.initial_state, spec)
        self.initial_warmstart = env.mj_init_data.qacc_warmstart.copy()  # (nv,)
        # the FULLPHYSICS vector is [time, qpos, qvel, act, ...]
        start = mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_TIME)
        self.qpos_slice = slice(start, start + m.nq)
        self.ctrl_table = np.stack([env.ctrl(a) for a in range(env.num_actions)])  # (625, nu)
        self._pool = rollout.Rollout(nthread=self.threads if self.threads > 1 else 0)
        self._data = [mujoco.MjData(m) for _ in range(max(1, self.threads))]

    def controls(self, actions) -> np.ndarray:
        """``(B, A * physics_steps_per_action, nu)`` float64 per-physics-step controls."""
        ctrl = self.ctrl_table[np.asarray(actions)]  # (B, A, nu)
        return np.repeat(ctrl, self.env.physics_steps_per_action, axis=1)

    def prepare(self, actions) -> dict:
        """All the rollout's arrays, the output included, allocated before timing."""
        control = self.controls(actions)
        b, t = control.shape[:2]
        return {
            "model": [self.model] * b,
            "initial_state": np.tile(self.initial_state, (b, 1)),
            "initial_warmstart": np.tile(self.initial_warmstart, (b, 1)),
            "control": control,
            "state": np.empty((b, t, self.initial_state.size)),
        }

    def rollout(self, prepared: dict) -> np.ndarray:
        """Runs the prepared rollouts; returns the ``(B, nq)`` final qpos."""
        state, _ = self._pool.rollout(
            prepared["model"],
            self._data,
            prepared["initial_state"],
            prepared["control"],
            initial_warmstart=prepared["initial_warmstart"],
            state=prepared["state"],
        )
        return state[:, -1, self.qpos_slice]

    def final_qpos(self, actions) -> np.ndarray:
        return self.rollout(self.prepare(actions)).copy()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _hand_row(bench, batch, opts, env, wall, dev, **extra) -> dict:
    physics = batch * opts.hand_actions * env.physics_steps_per_action
    return {
        "bench": bench,
        "batch": batch,
        "actions": opts.hand_actions,
        "physics_steps_per_action": env.physics_steps_per_action,
        "steps_per_s": physics / wall,
        "action_steps_per_s": batch * opts.hand_actions / wall,
        **extra,
        "wall_s": wall,
        "device": dev,
    }


def bench_hand(opts: Options, log) -> list[dict]:
    import jax

    env = hand_env()
    rows, dev, cpu = [], device(), host_cpu()
    with CHandRollout(env, opts.threads) as c_all:
        for batch in opts.hand_batches:
            actions = hand_actions(batch, opts.hand_actions, opts.seed)
            prepared = c_all.prepare(actions)
            warmup, walls, q_c = time_calls(
                lambda i, p=prepared: c_all.rollout(p), opts.repeats, opts.row_budget_s
            )
            q_c = q_c.copy()
            c_row = _hand_row(
                "hand_c", batch, opts, env, statistics.median(walls), dev,
                threads=opts.threads, compile_s=None, warmup_s=warmup, repeats=len(walls),
                cpu=cpu, dtype=str(q_c.dtype),
            )  # fmt: skip
            del prepared

            compiled, compile_s = compiled_hand_rollout(batch, opts.hand_actions)
            actions_dev = jax.device_put(actions)
            warmup, walls, out = time_calls(
                lambda i, c=compiled, a=actions_dev: jax.block_until_ready(c(a)),
                opts.repeats,
                opts.row_budget_s,
            )
            q_mjx = np.asarray(out[0])
            mjx_row = _hand_row(
                "hand_mjx", batch, opts, env, statistics.median(walls), dev,
                compile_s=compile_s, warmup_s=warmup, repeats=len(walls), dtype=str(q_mjx.dtype),
                qpos_err_vs_c=float(np.abs(q_mjx - q_c).max()),
            )  # fmt: skip
            mjx_row["mjx_over_c"] = mjx_row["steps_per_s"] / c_row["steps_per_s"]
            for row in (mjx_row, c_row):
                rows.append(row)
                log(row)

    batch = min(SINGLE_THREAD_BATCH, max(opts.hand_batches))
    with CHandRollout(env, 1) as c_one:
        prepared = c_one.prepare(hand_actions(batch, opts.hand_actions, opts.seed))
        warmup, walls, q = time_calls(
            lambda i: c_one.rollout(prepared), opts.repeats, opts.row_budget_s
        )
        row = _hand_row(
            "hand_c", batch, opts, env, statistics.median(walls), dev,
            threads=1, compile_s=None, warmup_s=warmup, repeats=len(walls), cpu=cpu,
            dtype=str(q.dtype),
        )  # fmt: skip
        rows.append(row)
        log(row)
    return rows


# ------------------------------------------------------------------------------------------------
# suite entry point, table, CLI


def run(args=None, /, **overrides) -> list[dict]:
    """Runs the environment benchmarks; see :func:`make_options` for the arguments and the module
    docstring for the rows."""
    opts = make_options(args, **overrides)

    def log(row: dict) -> None:
        if opts.progress:
            print(format_row(row), file=sys.stderr, flush=True)

    rows = []
    if opts.arm:
        rows += bench_arm(opts, log)
    if opts.hand:
        rows += bench_hand(opts, log)
    return rows


def _si(x) -> str:
    return "-" if x is None else f"{x:.3g}"


def format_row(row: dict) -> str:
    if row["bench"] == "arm":
        size = f"dof={row['dof']:<3d} B={row['batch']}"
        threads = ""
        note = f"{row['action_set']}, {row['num_actions']} actions, T={row['steps']}"
    else:
        size = f"B={row['batch']}"
        threads = str(row.get("threads", ""))
        note = f"{row['actions']} actions x {row['physics_steps_per_action']} physics steps"
        if "mjx_over_c" in row:
            note += f"; MJX/C {row['mjx_over_c']:.3g}, max|qpos - C| {row['qpos_err_vs_c']:.1e}"
    return (
        f"{row['bench']:<9} {size:<18} {threads:>4} {row['steps_per_s']:>10.3g}"
        f" {_si(row.get('action_steps_per_s')):>10} {1e3 * row['wall_s']:>10.3g}"
        f" {row['repeats']:>4} {_si(row['compile_s']):>8} {row['dtype']:<8} {note}"
    )


def header_lines() -> list[str]:
    import jax
    import mujoco

    return [
        f"device: {device()}",
        f"host CPU (C MuJoCo): {host_cpu()}",
        f"jax {jax.__version__}, mujoco {mujoco.__version__}",
    ]


def format_table(rows: list[dict]) -> str:
    head = (
        f"{'bench':<9} {'size':<18} {'thr':>4} {'steps/s':>10} {'act-st/s':>10} {'wall ms':>10}"
        f" {'reps':>4} {'compile':>8} {'dtype':<8} note"
    )
    return "\n".join([*header_lines(), head, *(format_row(r) for r in rows)])


def _int_list(text: str) -> tuple[int, ...]:
    """``"1,64,2^20"`` -> ``(1, 64, 1048576)``."""
    out = []
    for item in text.split(","):
        item = item.strip().replace("**", "^")
        base, _, exp = item.partition("^")
        try:
            out.append(int(base) ** int(exp) if exp else int(base))
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected integers like 1,64,2^20, got {text!r}")
    return tuple(out)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="smaller sizes, fewer repeats (CPU smoke)")
    p.add_argument("--json", help=f"output file (default {DEFAULT_JSON.relative_to(ROOT)})")
    p.add_argument("--arm-dofs", type=_int_list, help="default 4,10,20,100")
    p.add_argument("--arm-batches", type=_int_list, help="default 1,64,1024,16384,65536[,2^20]")
    p.add_argument("--hand-batches", type=_int_list,
                   help="default 10,64,256,1024,4096 (quick 10,64)")  # fmt: skip
    p.add_argument("--steps", type=int, help="arm steps per rollout (default 50)")
    p.add_argument("--hand-actions", type=int, help="hand actions per rollout (default 4)")
    p.add_argument("--repeats", type=int, help="timed calls per row (default 5, quick 3)")
    p.add_argument("--row-budget", dest="row_budget_s", type=float,
                   help="seconds of timed calls per row (default 2, quick 0.3)")  # fmt: skip
    p.add_argument("--threads", type=int, help="C MuJoCo threads (default: all usable CPUs)")
    p.add_argument("--seed", type=int)
    p.add_argument("--no-arm", dest="arm", action="store_false")
    p.add_argument("--no-hand", dest="hand", action="store_false")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        opts = make_options(args)
    except ValueError as e:
        print(f"bench_envs: error: {e}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    rows = run(**dataclasses.asdict(opts))
    total = time.perf_counter() - t0
    print(format_table(rows))
    print(f"total {total:.1f} s")
    out = Path(args.json) if args.json else DEFAULT_JSON
    out.parent.mkdir(parents=True, exist_ok=True)
    import jax
    import mujoco

    from kdpp_jax.checkpoint import write_atomic

    record = {
        "device": device(),
        "host_cpu": host_cpu(),
        "jax": jax.__version__,
        "mujoco": mujoco.__version__,
        "options": dataclasses.asdict(opts),
        "total_s": total,
        "rows": rows,
    }
    write_atomic(out, lambda f: f.write((json.dumps(record, indent=1) + "\n").encode()))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
