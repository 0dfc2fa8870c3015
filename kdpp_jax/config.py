"""Typed, validated run configuration: TOML files plus ``--set section.key=value`` overrides.

A config has four sections:

* ``[env]``: ``name`` (``"arm"`` or ``"hand"``), ``module`` (the Python module whose
  ``make(name, **kwargs)`` builds it, default ``"envs"``), and every other key is a keyword of that
  environment's constructor, checked against its signature.
* ``[kdpp]``: the fields of :class:`kdpp_jax.learner.LearnerConfig`.
* ``[run]``: :class:`RunConfig` (seeds, numerics).
* ``[algo]`` (optional): :class:`AlgoConfig`, which learner runs (KDPP or one of the paper's
  baselines, :mod:`kdpp_jax.baselines`) and the baselines' own settings; the baselines take every
  shared setting (I, J, T, gamma, eta, sigma, ...) from ``[kdpp]``.

Every mistake raises :class:`ConfigError` with one line that names the key; the command line turns it
into exit code 2 without a traceback.
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib
import inspect
import math
import tomllib
from pathlib import Path
from typing import Any

from kdpp_jax.gram import GRAM_BLOCK
from kdpp_jax.kernels import FLOAT32_ALGORITHMS, MATMUL_PRECISIONS
from kdpp_jax.learner import LearnerConfig
from kdpp_jax.linalg import CHOLESKY_FORMS, TRIANGULAR_SOLVES
from kdpp_jax.rollout import EXPLORE_SCHEDULES


class ConfigError(ValueError):
    """A problem with a config file or an override, described in one line."""


@dataclasses.dataclass(frozen=True)
class RunConfig:
    seed: int = 0
    seeds: int = 1
    #: matmul precision of kernel and preference products: "highest" (true float32), "high",
    #: "default", or (float32 runs only) one of XLA's split float32 algorithms "bf16x6", "bf16x3",
    #: "tf32x3" (on a GPU; elsewhere they run as "highest"); see kdpp_jax.kernels and README
    #: "Numerics"
    precision: str = "highest"
    #: the form of the learner's wide triangular solves against the dictionary factor: "xla" (one
    #: solve) or "blocked" (matmuls and small diagonal solves); see kdpp_jax.linalg (KDPP only)
    triangular_solve: str = "xla"
    #: the form of the Cholesky factorisation of the learner's M x M system: "xla" (one call),
    #: "blocked" (left-looking: matmuls, small diagonal factors and panel solves) or
    #: "right_looking" (matmuls and small diagonal factors); see kdpp_jax.linalg (KDPP only)
    cholesky: str = "xla"
    #: new dictionary points per step of the kept ``P P^T``'s update (float64 KDPP,
    #: :func:`kdpp_jax.gram.extend_gram`): each step costs two triangular solves against the
    #: C x C factor whatever its width (with ``gram_inverse``: one pass of products over the
    #: stored samples), so a GPU, where such a solve's time barely grows with its columns, may
    #: want fewer, wider steps (docs/performance.md, "The kept P P^T's block");
    #: any value gives the same G up to rounding (tested); above the dictionary's capacity it
    #: acts as the capacity. KDPP in float64 only (float32 recomputes the normal equations)
    gram_block: int = GRAM_BLOCK
    #: keep ``L^-1`` of the dictionary factor in the state, extended by the new points' rows each
    #: iteration (:func:`kdpp_jax.linalg.extend_lower_inverse`), and make every solve of the kept
    #: ``P P^T``'s update, of ``P y``, of alpha and of the growth's projection a product with it:
    #: on a GPU a matmul runs at its full rate where a narrow triangular solve did not
    #: (docs/performance.md, "The kept inverse"). The same result up to rounding (tested). On an
    #: H100 the hand-size update took 11.4 ms against 23.6 ms (2026-12-21, with gram_block =
    #: 512); off by default for its memory, one more C x C float64 array per seed
    #: (``configs/hand.toml`` sets it). KDPP in float64 only
    gram_inverse: bool = False
    #: run the whole learner in float64 (default; see README "Numerics": in float32 the whitened
    #: solve and the ALD test lose the accuracy the DPP recursion needs on CPU)
    x64: bool = True
    #: keep XLA's Triton GEMM fusions in the compiled iteration on a GPU (XLA's default). Off by
    #: default: without them the first iteration compiled 1.9-2.8x faster for 0-5% slower
    #: iterations (one H200; kdpp_jax.train.STEP_COMPILER_OPTIONS, docs/performance.md "The
    #: compilation cache"); a run of very many iterations may want them on. No effect on a CPU
    triton_gemm: bool = False
    #: devices the samples and trajectories are split over (1: no sharding; 0: every visible
    #: device); ``kdpp.num_trajectories`` must be a multiple of it (see README "Many devices")
    devices: int = 1


#: the learners ``algo.name`` selects
ALGORITHMS = ("kdpp", "klspi", "dpp", "lspi")


@dataclasses.dataclass(frozen=True)
class AlgoConfig:
    """Which learner runs, and the settings of the baselines (unused by KDPP)."""

    #: "kdpp" (Algorithm 1), or a baseline of Section IV: "klspi", "dpp" (linear, RBF grid), "lspi"
    name: str = "kdpp"
    #: RBFs per state dimension of the DPP/LSPI grid (the paper: 9)
    state_centers: int = 9
    #: RBFs per action-code dimension of the grid action features (the paper: 3)
    action_centers: int = 3
    #: "grid" (RBFs on the action codes), "onehot" (one indicator per action), "auto": grid for the
    #: product action set, one-hot otherwise (:mod:`kdpp_jax.baselines.features`)
    action_features: str = "auto"
    #: DPP/LSPI: "peak" (the paper's RBFs, each peaking at 1, so k(x, x) ~ 1.77^d) or "unit"
    #: (each dimension's RBFs scaled so k = 1 at the grid's centre, KDPP's kernel scale): with
    #: "peak" a ridge of 1e-4 falls below float64 rounding of K from about 40 state dimensions
    #: (:mod:`kdpp_jax.baselines.features`, "Feature scale")
    feature_scale: str = "peak"
    #: LSPI/KLSPI: rounds of (greedy policy, LSTD-Q) on the stored samples per iteration
    policy_iterations: int = 1
    #: LSPI/KLSPI: the LSTD-Q regulariser lambda
    ridge: float = 1e-4
    #: LSPI: "matrix" forms the N x N state kernel K_s(S, S) of the stored samples once per fit
    #: (one grid-kernel pass; the system's rows, the greedy policy on the next states and the
    #: Bellman residual read it), "stream" evaluates the kernel chunk by chunk where each needs it
    #: (three passes) and holds one N x N array less; "auto" (the default): "matrix" when its
    #: estimate (3.25 N^2) fits ``max_dual_gb``, else "stream"
    state_gram: str = "auto"
    #: DPP/LSPI: the largest estimated peak memory of the N x N dual system, in 10^9 bytes; above
    #: it the run is reported intractable instead of started
    max_dual_gb: float = 40.0
    #: how many leading-block sizes (up to the capacity) the N x N dual solve (DPP, LSPI), or
    #: KLSPI's fit and KDPP's regression on the dictionary, pick from: the smallest that holds
    #: every stored sample or dictionary point (vmapped seeds: the largest of theirs); 1: always
    #: the whole capacity
    num_block_sizes: int = 8
    #: DPP: jittered Cholesky retries of a failed factorisation (KDPP's escalation, 1e-7, 1e-6, ...
    #: times the mean diagonal); 0 drops them, and with them the rebuilt N x N system XLA
    #: allocates for them whether or not one runs (3.16 -> 2.04 N^2 at N = 30720): a failed
    #: factorisation then keeps the previous state (``solve_ok`` false)
    jitter_tries: int = 8
    #: DPP: keep the Cholesky factor of the dual system in the state and extend it by the new
    #: samples' rows each iteration (the Gram matrix of stored samples never changes), instead of
    #: refactoring it: B N^2 FLOPs instead of N^3 / 3, and one N x N array (the factor) instead of
    #: 2-3. The state is then N x N per seed, so seeds run one after another as sub-runs
    #: (``kdpp-train``); ``jitter_tries`` is unused (a failed extension keeps the previous state)
    incremental_factor: bool = False


@dataclasses.dataclass(frozen=True)
class Config:
    env: dict
    kdpp: LearnerConfig
    run: RunConfig
    algo: AlgoConfig = AlgoConfig()

    @property
    def env_name(self) -> str:
        return self.env["name"]

    @property
    def env_kwargs(self) -> dict:
        return {k: v for k, v in self.env.items() if k not in ("name", "module")}

    def to_dict(self) -> dict:
        return {"env": dict(self.env), "kdpp": dataclasses.asdict(self.kdpp),
                "run": dataclasses.asdict(self.run), "algo": dataclasses.asdict(self.algo)}


SECTIONS = ("env", "kdpp", "run", "algo")


def _suggest(name: str, options) -> str:
    close = difflib.get_close_matches(name, list(options), n=1, cutoff=0.5)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _type_name(value) -> str:
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string",
            list: "a list", tuple: "a list"}.get(type(value), type(value).__name__)


def _coerce(key: str, value, default):
    """Checks ``value`` against the type of ``default``; ints are accepted where floats are."""
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(default, float):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        value = float(value) if ok else value
        if ok and not math.isfinite(value):
            raise ConfigError(f"{key} must be a finite number, got {value!r}")
    elif isinstance(default, (list, tuple)):
        ok = isinstance(value, (list, tuple))
        value = tuple(value) if ok else value
    elif isinstance(default, str):
        ok = isinstance(value, str)
    else:
        ok = True
    if not ok:
        raise ConfigError(f"{key} must be {_type_name(default)}, got {value!r}")
    return value


def _dataclass_from(section: str, cls, table: dict):
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for k, v in table.items():
        if k not in fields:
            raise ConfigError(f"unknown key {section}.{k}{_suggest(k, fields)}")
        kwargs[k] = _coerce(f"{section}.{k}", v, fields[k].default)
    return cls(**kwargs)


def _check_range(cfg: Config) -> None:
    k, r, a = cfg.kdpp, cfg.run, cfg.algo
    sections = {"kdpp": k, "run": r, "algo": a}

    def need(cond, key, msg):
        if not cond:
            section, name = key.split(".")
            raise ConfigError(f"{key} {msg}, got {getattr(sections[section], name)!r}")

    need(0.0 < k.gamma < 1.0, "kdpp.gamma", "must lie in (0, 1)")
    need(k.eta > 0.0, "kdpp.eta", "must be > 0")
    need(k.sigma > 0.0, "kdpp.sigma", "must be > 0")
    need(0.0 < k.tol < 1.0, "kdpp.tol", "must lie in (0, 1) (the kernel has k(x, x) = 1)")
    need(k.eta_explore >= 0.0, "kdpp.eta_explore", "must be >= 0")
    need(k.explore_schedule in EXPLORE_SCHEDULES, "kdpp.explore_schedule",
         "must be one of " + ", ".join(map(repr, EXPLORE_SCHEDULES)))
    need(k.state_length_scale > 0.0, "kdpp.state_length_scale", "must be > 0")
    need(k.action_length_scale > 0.0, "kdpp.action_length_scale", "must be > 0")
    need(k.num_trajectories >= 1, "kdpp.num_trajectories", "must be >= 1")
    need(k.steps_per_trajectory >= 1, "kdpp.steps_per_trajectory", "must be >= 1")
    need(k.test_steps >= 1, "kdpp.test_steps", "must be >= 1")
    need(k.max_iterations >= 1, "kdpp.max_iterations", "must be >= 1")
    need(k.sweeps >= 1, "kdpp.sweeps", "must be >= 1")
    need(k.chunk_size >= 1, "kdpp.chunk_size", "must be >= 1")
    need(0.0 < k.jitter < k.tol, "kdpp.jitter", f"must lie in (0, tol = {k.tol})")
    if k.dictionary_capacity < k.samples_per_iteration:
        raise ConfigError(
            f"kdpp.dictionary_capacity must be at least the {k.samples_per_iteration} samples one "
            f"iteration can add (num_trajectories x steps_per_trajectory), got {k.dictionary_capacity}")
    # int32 counters index the sample store; keep every buffer well inside them
    need(k.max_iterations <= 100_000, "kdpp.max_iterations", "must be <= 100000")
    need(k.chunk_size <= 1 << 20, "kdpp.chunk_size", "must be <= 1048576")
    need(k.dictionary_capacity <= 1 << 17, "kdpp.dictionary_capacity", "must be <= 131072")
    if k.store_capacity >= 1 << 31:
        raise ConfigError(
            f"kdpp.max_iterations x num_trajectories x steps_per_trajectory = {k.store_capacity} "
            "samples exceeds the 2^31 the sample store can index")
    need(r.seeds >= 1, "run.seeds", "must be >= 1")
    need(r.seed >= 0, "run.seed", "must be >= 0")
    need(r.devices >= 0, "run.devices", "must be >= 0 (0: every visible device)")
    if r.devices > 1 and k.num_trajectories % r.devices:
        raise ConfigError(f"kdpp.num_trajectories = {k.num_trajectories} must be a multiple of "
                          f"run.devices = {r.devices} (trajectories are split over the devices)")
    need(r.precision in MATMUL_PRECISIONS, "run.precision",
         "must be one of " + ", ".join(map(repr, MATMUL_PRECISIONS)))
    need(r.triangular_solve in TRIANGULAR_SOLVES, "run.triangular_solve",
         "must be one of " + ", ".join(map(repr, TRIANGULAR_SOLVES)))
    need(r.cholesky in CHOLESKY_FORMS, "run.cholesky",
         "must be one of " + ", ".join(map(repr, CHOLESKY_FORMS)))
    need(r.gram_block >= 1, "run.gram_block", "must be >= 1")
    for key, default in (("triangular_solve", "xla"), ("cholesky", "xla"),
                         ("gram_block", GRAM_BLOCK)):
        if getattr(r, key) != default and a.name != "kdpp":
            raise ConfigError(f"run.{key} = {getattr(r, key)!r} applies to KDPP only "
                              f"(algo.name = {a.name!r})")
    if r.gram_inverse and a.name != "kdpp":
        raise ConfigError(f"run.gram_inverse applies to KDPP only (algo.name = {a.name!r})")
    if r.gram_inverse and not r.x64:
        raise ConfigError("run.gram_inverse applies to float64 runs only (run.x64 = true): "
                          "float32 recomputes the normal equations instead of keeping P P^T "
                          "(with run.x64 = false set run.gram_inverse = false too)")
    if r.gram_block != GRAM_BLOCK and not r.x64:
        raise ConfigError(f"run.gram_block = {r.gram_block} applies to float64 runs only "
                          "(run.x64 = true): float32 recomputes the normal equations instead of "
                          "keeping P P^T")
    if k.explore_schedule != "constant" and a.name in ("lspi", "klspi"):
        # their soft-max is on Q, whose scale does not grow with t as Psi's does
        raise ConfigError(f"kdpp.explore_schedule = {k.explore_schedule!r} applies to the DPP "
                          f"learners (KDPP, DPP) only (algo.name = {a.name!r})")
    if a.incremental_factor and a.name != "dpp":
        raise ConfigError(f"algo.incremental_factor applies to DPP only (algo.name = "
                          f"{a.name!r}): LSPI's system changes with its greedy policy")
    if a.incremental_factor and not r.x64:
        # no jittered retries on that path: a failed extension faults the iteration, and a
        # float32 factor of K + sigma^2 I at sigma = 0.01 has no digits to spare
        raise ConfigError("algo.incremental_factor needs run.x64 = true (the kept factor is "
                          "extended without jittered retries)")
    if r.precision in FLOAT32_ALGORITHMS and r.x64:
        raise ConfigError(f"run.precision = {r.precision!r} is a float32 algorithm; set "
                          f"run.x64 = false to use it (float64 runs use 'highest')")
    if a.name not in ALGORITHMS:
        raise ConfigError(f"algo.name must be one of {', '.join(map(repr, ALGORITHMS))}, got "
                          f"{a.name!r}{_suggest(a.name, ALGORITHMS)}")
    need(2 <= a.state_centers <= 1000, "algo.state_centers", "must lie in [2, 1000]")
    need(2 <= a.action_centers <= 1000, "algo.action_centers", "must lie in [2, 1000]")
    need(a.action_features in ("auto", "grid", "onehot"), "algo.action_features",
         "must be 'auto', 'grid' or 'onehot'")
    need(a.feature_scale in ("peak", "unit"), "algo.feature_scale", "must be 'peak' or 'unit'")
    need(1 <= a.policy_iterations <= 1000, "algo.policy_iterations", "must lie in [1, 1000]")
    need(a.ridge > 0.0, "algo.ridge", "must be > 0")
    need(a.state_gram in ("auto", "matrix", "stream"), "algo.state_gram",
         "must be 'auto', 'matrix' or 'stream'")
    need(a.max_dual_gb > 0.0, "algo.max_dual_gb", "must be > 0")
    need(a.num_block_sizes >= 1, "algo.num_block_sizes", "must be >= 1")
    need(0 <= a.jitter_tries <= 20, "algo.jitter_tries", "must lie in [0, 20]")


def _check_env(env: dict) -> dict:
    if "name" not in env:
        raise ConfigError("env.name is missing (e.g. name = \"arm\")")
    if not isinstance(env["name"], str):
        raise ConfigError(f"env.name must be a string, got {env['name']!r}")
    module_name = env.get("module", "envs")
    if not isinstance(module_name, str):
        raise ConfigError(f"env.module must be a string, got {module_name!r}")
    try:
        module = importlib.import_module(module_name)
        cls = module.environment_class(env["name"])
    except ImportError as e:
        raise ConfigError(f"env.module {module_name!r} cannot be imported: {e}") from None
    except AttributeError:
        raise ConfigError(f"env.module {module_name!r} has no environment_class(name) and make(name)"
                          ) from None
    except (ValueError, KeyError) as e:
        raise ConfigError(f"env.name: {e}") from None
    params = inspect.signature(cls.__init__).parameters
    out = {"name": env["name"], "module": module_name}
    for key, value in env.items():
        if key in ("name", "module"):
            continue
        if key not in params or key == "self":
            valid = [p for p in params if p != "self"]
            raise ConfigError(f"unknown key env.{key} for env {env['name']!r}{_suggest(key, valid)}")
        default = params[key].default
        out[key] = _coerce(f"env.{key}", value, default) if default is not inspect._empty else value
    return out


def parse_override(text: str) -> tuple[str, str, Any]:
    """``"section.key=value"`` -> (section, key, value); the value is read as a TOML literal,
    and as a bare string when it is not one."""
    if "=" not in text or "." not in text.split("=", 1)[0]:
        raise ConfigError(f"--set expects section.key=value, got {text!r}")
    lhs, raw = text.split("=", 1)
    section, key = lhs.strip().split(".", 1)
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return section, key, value


def config_from_dict(data: dict) -> Config:
    for section in data:
        if section not in SECTIONS:
            raise ConfigError(f"unknown section [{section}]{_suggest(section, SECTIONS)}")
        if not isinstance(data[section], dict):
            raise ConfigError(f"[{section}] must be a table of keys")
    cfg = Config(
        env=_check_env(dict(data.get("env", {}))),
        kdpp=_dataclass_from("kdpp", LearnerConfig, data.get("kdpp", {})),
        run=_dataclass_from("run", RunConfig, data.get("run", {})),
        algo=_dataclass_from("algo", AlgoConfig, data.get("algo", {})),
    )
    _check_range(cfg)
    return cfg


def load_config(path: str | Path, overrides=()) -> Config:
    """Reads a TOML config, applies ``section.key=value`` overrides, validates."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {str(path)!r} not found")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: malformed TOML: {e}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text file") from None
    for text in overrides:
        section, key, value = parse_override(text)
        if section not in SECTIONS:
            raise ConfigError(f"unknown section [{section}] in --set {text!r}{_suggest(section, SECTIONS)}")
        table = data.setdefault(section, {})
        if not isinstance(table, dict):
            raise ConfigError(f"[{section}] must be a table of keys")
        table[key] = value
    return config_from_dict(data)
