"""Config validation and the command line: every bad input gives one clear line and exit code 2."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import TINY_TOML
from kdpp_jax.config import ConfigError, load_config, parse_override
from kdpp_jax.train import main, step_compiler_options

ROOT = Path(__file__).resolve().parents[1]

TINY = TINY_TOML


def write(tmp_path, text, name="c.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize("configs", sorted((ROOT / "configs").glob("*.toml")), ids=lambda p: p.name)
def test_shipped_configs_are_valid(configs):
    cfg = load_config(configs)
    # the paper's settings (arm4 and arm20 use eta = 1e-3, arm10_10x50 sigma = 0.001, measured and
    # explained in their configs)
    assert cfg.kdpp.gamma == 0.95
    assert cfg.kdpp.sigma == (1e-3 if configs.name == "arm10_10x50.toml" else 0.01)
    assert cfg.kdpp.eta == (1e-3 if configs.name in ("arm4.toml", "arm20.toml") else 1e-4)
    assert cfg.kdpp.tol == 1e-4
    if cfg.env_name == "arm":  # README, "Length scales": 1.5 rad where measured (4 and 10 DOF;
        n = cfg.env["num_joints"]  # 1.2 at 10 x 50), the first rule 0.75 sqrt(N) where not yet
        expected = 1.5 if n in (4, 10) else 0.75 * n**0.5
        expected = 1.2 if configs.name == "arm10_10x50.toml" else expected
        assert abs(cfg.kdpp.state_length_scale - expected) < 0.03 * n**0.5


@pytest.mark.parametrize(
    "override, message",
    [
        ("kdpp.gama=0.9", "unknown key kdpp.gama (did you mean 'gamma'?)"),
        ("kdpp.gamma=1.5", "kdpp.gamma must lie in (0, 1)"),
        ("kdpp.gamma='high'", "kdpp.gamma must be a number"),
        ("kdpp.tol=-1e-4", "kdpp.tol must lie in (0, 1)"),
        ("kdpp.sigma=0", "kdpp.sigma must be > 0"),
        ("kdpp.num_trajectories=0", "kdpp.num_trajectories must be >= 1"),
        ("kdpp.dictionary_capacity=10", "kdpp.dictionary_capacity must be at least the 24 samples"),
        ("kdpp.max_iterations=2.5", "kdpp.max_iterations must be an integer"),
        ("run.x64=1", "run.x64 must be a boolean"),
        ("run.precision='fast'", "run.precision must be one of 'highest', 'high', 'default', "
                                 "'bf16x6', 'bf16x3', 'tf32x3'"),
        ("run.precision='bf16x6'", "run.precision = 'bf16x6' is a float32 algorithm; set "
                                   "run.x64 = false"),
        ("run.triangular_solve='cublas'", "run.triangular_solve must be one of 'xla', 'blocked'"),
        ("run.cholesky='potrf'", "run.cholesky must be one of 'xla', 'blocked'"),
        ("run.gram_block=0", "run.gram_block must be >= 1"),
        ("algo.jitter_tries=-1", "algo.jitter_tries must lie in [0, 20]"),
        ("algo.incremental_factor=true", "algo.incremental_factor applies to DPP only"),
        ("algo.feature_scale='max'", "algo.feature_scale must be 'peak' or 'unit'"),
        ("kdpp.explore_schedule='linear'", "kdpp.explore_schedule must be one of 'constant', "
                                           "'per_update'"),
        ("env.num_jonts=3", "unknown key env.num_jonts for env 'arm' (did you mean 'num_joints'?)"),
        ("env.name='cartpole'", "env.name: unknown environment 'cartpole'"),
        ("envv.name='arm'", "unknown section [envv]"),
        ("kdpp.gamma", "--set expects section.key=value"),
        ("kdpp.eta=inf", "kdpp.eta must be a finite number"),
        ("kdpp.chunk_size=100000000000", "kdpp.chunk_size must be <= 1048576"),
        ("env.module='json'", "env.module 'json' has no environment_class"),
        ("env.target=[1.0, 2.0, 3.0]", None),
    ],
)
def test_bad_values_name_the_key(tmp_path, override, message):
    from kdpp_jax.train import build_env

    with pytest.raises(ConfigError) as e:
        build_env(load_config(write(tmp_path, TINY), [override]))  # constructor errors too
    assert message is None or message in str(e.value)
    assert "\n" not in str(e.value)


def test_bad_files(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.toml")
    with pytest.raises(ConfigError, match="malformed TOML"):
        load_config(write(tmp_path, "[kdpp\ngamma = "))
    with pytest.raises(ConfigError, match="env.name is missing"):
        load_config(write(tmp_path, "[kdpp]\ngamma = 0.9\n"))


def test_override_parsing():
    assert parse_override("kdpp.eta=1e-3") == ("kdpp", "eta", 1e-3)
    assert parse_override("env.target=[0.5, 0.1]") == ("env", "target", [0.5, 0.1])
    assert parse_override("env.name=arm") == ("env", "name", "arm")


def test_cli_errors_exit_2_with_one_line(tmp_path, capsys):
    cfg = write(tmp_path, TINY)
    assert main([str(cfg), "--set", "kdpp.tol=-1", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["kdpp-train: error: kdpp.tol must lie in (0, 1) (the kernel has k(x, x) = 1), got -1.0"]
    assert main([str(cfg), "--set", "env.num_joints=0", "--out", str(tmp_path / "o")]) == 2
    assert "num_joints must be >= 1" in capsys.readouterr().err
    assert main([str(cfg), "--out", "/proc/kdpp-unwritable"]) == 2
    assert "is not writable" in capsys.readouterr().err
    assert main(["--resume", str(tmp_path / "nope")]) == 2
    assert "is not a directory" in capsys.readouterr().err
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main([str(cfg), "--out", str(blocker)]) == 2
    assert "is not a directory" in capsys.readouterr().err


def test_cli_end_to_end_subprocess(tmp_path):
    cfg = write(tmp_path, TINY)
    out = tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run(
        [sys.executable, "-m", "kdpp_jax.train", str(cfg), "--seeds", "2", "--out", str(out),
         "--compile-cache", str(tmp_path / "cache")],
        capture_output=True, text=True, timeout=300,
        env=dict(env, JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0"),
    )
    assert proc.returncode == 0, proc.stderr
    assert any((tmp_path / "cache").iterdir())  # the compiled programs kept for the next run
    assert "success" in proc.stdout and "[" in proc.stderr  # summary line and a progress bar
    summary = json.loads((out / "summary.json").read_text())
    for key in ("success_rate", "iterations_to_success", "dictionary_size", "wall_s"):
        assert key in summary
    assert len(summary["iterations_to_success"]) == 2 and len(summary["dictionary_size"]) == 2
    assert summary["compiler_options"] == step_compiler_options()  # the CPU's: none
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert {r["seed"] for r in rows} == {0, 1}
    for key in ("test_return", "final_reward", "dictionary_size", "samples", "wall_s"):
        assert key in rows[0]
    # per-step traces of the greedy test rollout (test_steps = 8)
    assert len(rows[0]["trace_reward"]) == 8 and len(rows[0]["trace_distance"]) == 8
    np_sum = sum(rows[0]["trace_reward"])
    assert abs(np_sum - rows[0]["test_return"]) < 1e-6 * max(1.0, abs(np_sum))
    assert json.loads((out / "config.json").read_text())["env"]["num_joints"] == 2


def test_compile_cache_directory_follows_flag_environment_default(tmp_path):
    """--no-compile-cache, else --compile-cache, else JAX_COMPILATION_CACHE_DIR, else
    $XDG_CACHE_HOME/kdpp-jax/xla (~/.cache without it); a directory that cannot be made turns
    the cache off with a warning, and the run goes on."""
    import jax

    from kdpp_jax.train import compile_cache_dir, default_compile_cache, parse_args, use_compile_cache

    env = {"JAX_COMPILATION_CACHE_DIR": "/j", "XDG_CACHE_HOME": "/x"}
    assert compile_cache_dir("/f", False, env) == "/f"
    assert compile_cache_dir(None, False, env) == "/j"
    assert compile_cache_dir(None, False, {"XDG_CACHE_HOME": "/x"}) == "/x/kdpp-jax/xla"
    assert compile_cache_dir(None, True, env) is None
    assert default_compile_cache({}) == Path("~/.cache/kdpp-jax/xla").expanduser()
    args = parse_args(["c.toml", "--compile-cache", "/f"])
    assert (args.compile_cache, args.no_compile_cache) == ("/f", False)
    with pytest.raises(SystemExit):
        parse_args(["c.toml", "--compile-cache", "/f", "--no-compile-cache"])
    before = jax.config.jax_compilation_cache_dir
    try:
        with pytest.warns(RuntimeWarning, match="cannot be made"):
            assert use_compile_cache("/proc/kdpp-no-cache/xla") is None
        assert not jax.config.jax_enable_compilation_cache
        assert use_compile_cache(str(tmp_path / "c")) == str(tmp_path / "c")
        assert (tmp_path / "c").is_dir() and jax.config.jax_enable_compilation_cache
    finally:  # the session's cache, as conftest set it
        jax.config.update("jax_enable_compilation_cache", True)
        jax.config.update("jax_compilation_cache_dir", before)


def test_float32_algorithm_runs_as_highest_on_the_cpu(tmp_path):
    import jax

    from kdpp_jax.train import build_learner

    if jax.default_backend() != "cpu":
        pytest.skip("on a GPU the algorithm itself runs")
    cfg = load_config(write(tmp_path, TINY), ["run.x64=false", "run.precision='bf16x6'"])
    with pytest.warns(RuntimeWarning, match="'bf16x6' is a GPU tensor-core algorithm"):
        learner = build_learner(cfg)
    assert learner.precision is jax.lax.Precision.HIGHEST


def test_blocked_solves_are_for_kdpp_only(tmp_path):
    with pytest.raises(ConfigError, match="run.triangular_solve = 'blocked' applies to KDPP only"):
        load_config(write(tmp_path, TINY), ["run.triangular_solve='blocked'", "algo.name='klspi'"])
    with pytest.raises(ConfigError, match="run.cholesky = 'blocked' applies to KDPP only"):
        load_config(write(tmp_path, TINY), ["run.cholesky='blocked'", "algo.name='dpp'"])
    with pytest.raises(ConfigError, match="run.gram_block = 512 applies to KDPP only"):
        load_config(write(tmp_path, TINY), ["run.gram_block=512", "algo.name='dpp'"])
    with pytest.raises(ConfigError, match="run.gram_block = 512 applies to float64 runs only"):
        load_config(write(tmp_path, TINY), ["run.gram_block=512", "run.x64=false"])
    with pytest.raises(ConfigError, match="run.gram_inverse applies to KDPP only"):
        load_config(write(tmp_path, TINY), ["run.gram_inverse=true", "algo.name='lspi'"])
    with pytest.raises(ConfigError, match="run.gram_inverse applies to float64 runs only"):
        load_config(write(tmp_path, TINY), ["run.gram_inverse=true", "run.x64=false"])
    cfg = load_config(write(tmp_path, TINY), ["run.triangular_solve='blocked'",
                                              "run.cholesky='blocked'", "run.gram_block=32",
                                              "run.gram_inverse=true"])
    from kdpp_jax.train import build_learner

    learner = build_learner(cfg)
    assert (learner.solve, learner.factor, learner.gram_block) == ("blocked", "blocked", 32)
    assert learner.gram_inverse
    assert not build_learner(load_config(write(tmp_path, TINY))).gram_inverse


def test_kept_factor_is_dpp_in_float64_only(tmp_path):
    kept = ["algo.incremental_factor=true", "algo.name='dpp'"]
    with pytest.raises(ConfigError, match="incremental_factor needs run.x64 = true"):
        load_config(write(tmp_path, TINY), kept + ["run.x64=false"])
    assert load_config(write(tmp_path, TINY), kept).algo.incremental_factor


def test_explore_schedule_is_for_the_dpp_learners_only(tmp_path):
    for algo in ("lspi", "klspi"):
        with pytest.raises(ConfigError, match="applies to the DPP learners"):
            load_config(write(tmp_path, TINY), ["kdpp.explore_schedule='per_update'",
                                                f"algo.name='{algo}'"])
    for algo in ("kdpp", "dpp"):
        cfg = load_config(write(tmp_path, TINY), ["kdpp.explore_schedule='per_update'",
                                                  f"algo.name='{algo}'"])
        assert cfg.kdpp.explore_schedule == "per_update"


def test_triton_gemm_off_reaches_the_compiled_iteration_on_a_gpu_only(tmp_path, monkeypatch,
                                                                      restore_x64):
    """``run.triton_gemm``: kdpp-train's learner carries the backend's STEP_COMPILER_OPTIONS
    (a GPU: Triton GEMM fusions off) unless the key is true, and seed_batched compiles the
    iteration with them: an option XLA does not know fails the program, the real one compiles
    on this CPU too and changes nothing here."""
    import types

    import jax
    import jax.numpy as jnp
    import numpy as np

    import kdpp_jax.train as train

    off = {"xla_gpu_enable_triton_gemm": False}
    assert train.step_compiler_options(False, "gpu") == off
    assert train.step_compiler_options(True, "gpu") == {}
    assert train.step_compiler_options(False, "cpu") == {}
    cfg = write(tmp_path, TINY)
    assert train.build_learner(load_config(cfg)).compiler_options == train.step_compiler_options()
    monkeypatch.setitem(train.STEP_COMPILER_OPTIONS, jax.default_backend(), off)
    assert train.build_learner(load_config(cfg)).compiler_options == off
    assert train.build_learner(load_config(cfg, ["run.triton_gemm=true"])).compiler_options == {}
    assert train.build_learner(load_config(cfg, ["algo.name=dpp"])).compiler_options == off

    def step(state, key):  # a seed's "iteration": one matmul
        return state @ state.T, {"trace": jnp.trace(state)}

    x = jnp.asarray(np.random.default_rng(0).normal(size=(2, 8, 8)))
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    out = {}
    for name, options in (("none", None), ("off", off), ("unknown", {"xla_no_such_option": 1})):
        learner = types.SimpleNamespace(compiler_options=options, seed_batching="vmap")
        program = train.seed_batched(learner, step)
        if name == "unknown":
            with pytest.raises(Exception, match="xla_no_such_option"):
                program(x, keys)
        else:
            out[name] = jax.device_get(program(x, keys))
    np.testing.assert_array_equal(out["off"][0], out["none"][0])
    # kdpp-train's step compiled ahead of its first call (run_batched's memory_limit) keeps them
    learner = types.SimpleNamespace(compiler_options={"xla_no_such_option": 1},
                                    seed_batching="vmap", iteration=step)
    with pytest.raises(Exception, match="xla_no_such_option"):
        train.iteration_step(learner, 1).lower(x[:1], keys[:1], jnp.ones(1, bool)).compile()
