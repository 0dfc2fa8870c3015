"""The sharded iteration (samples and trajectories split over devices) gives the one-device result.

XLA's host platform is split into 4 CPU devices with
``XLA_FLAGS=--xla_force_host_platform_device_count=4``; that flag must be set before jax starts,
so the comparison runs in a subprocess.
"""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from kdpp_jax.config import ConfigError, load_config

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = textwrap.dedent("""
    import json, sys
    import jax, jax.numpy as jnp, numpy as np
    jax.config.update("jax_enable_x64", True)
    from envs.arm import PlanarArm
    from kdpp_jax.learner import LearnerConfig, data_mesh, make_learner
    from kdpp_jax.train import run_batched, stack_states

    assert len(jax.devices()) == 4, jax.devices()
    cfg = LearnerConfig(num_trajectories=8, steps_per_trajectory=10, test_steps=10,
                        max_iterations=3, dictionary_capacity=192, chunk_size=16,
                        state_length_scale=1.0)
    out = {}
    for k, inverse in ((1, False), (4, False), (4, True)):
        # one leading block: the whole capacity, as the sharded learner solves it; the last
        # keeps the factor's inverse (run.gram_inverse), replicated on every device
        learner = make_learner(PlanarArm(3), cfg, dtype=jnp.float64,
                               mesh=None if k == 1 else data_mesh(k), num_block_sizes=1,
                               gram_inverse=inverse)
        assert learner.block_sizes == (192,)
        seeds = 2
        keys = jax.random.split(jax.random.PRNGKey(3), seeds)
        rows, traces = [], []

        def on_iteration(t, m, a, w):
            rows.append(np.asarray(m["test_return"]).tolist())
            traces.append(learner.trace_count)

        state, _ = run_batched(learner, stack_states([learner.init()] * seeds), keys, 3,
                               on_iteration=on_iteration)
        sharding = str(state.samples.obs.sharding)
        state = jax.device_get(state)
        # Psi on fixed probe states, per seed (alpha itself is ill-conditioned; see below)
        probe = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (40, state.samples.obs.shape[-1])))
        psi = [np.asarray(learner.preferences_fn(
                   jax.tree_util.tree_map(lambda x: x[i], state.dictionary), state.alpha[i],
                   jax.tree_util.tree_map(lambda x: x[i], state.hyper).kernel)(probe)).tolist()
               for i in range(seeds)]
        # the store holds the same samples, laid out as k blocks: compare as multisets
        n = int(state.samples.count[0])
        obs = np.asarray(state.samples.obs[0])
        per = obs.shape[0] // k
        used = np.concatenate([obs[b * per: b * per + n // k] for b in range(k)])
        inv_err = None if state.inv is None else max(
            float(np.abs(state.inv[i] - np.linalg.inv(state.dictionary.chol[i])).max())
            for i in range(seeds))
        out[f"{k}{'inv' if inverse else ''}"] = dict(
            inv_err=inv_err,
            returns=rows,
            alpha=np.asarray(state.alpha).tolist(),
            psi=psi,
            count=np.asarray(state.dictionary.count).tolist(),
            samples=n,
            obs_sorted=np.sort(used.ravel()).tolist(),
            sharding=sharding,
            traces=traces,
        )
    print(json.dumps(out))
""")


@pytest.fixture(scope="module")
def sharded_vs_single():
    flags = os.environ.get("XLA_FLAGS", "")  # conftest's compile flag, kept
    env = dict(os.environ, XLA_FLAGS=f"{flags} --xla_force_host_platform_device_count=4".strip(),
               JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT))
    proc = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env,
                          cwd=ROOT, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    return out["1"], out["4"], out["4inv"]


def test_sharded_iteration_equals_single_device(sharded_vs_single):
    import numpy as np

    one, four, _ = sharded_vs_single
    assert one["count"] == four["count"] and min(one["count"]) > 10
    assert one["samples"] == four["samples"] == 3 * 80
    np.testing.assert_allclose(one["obs_sorted"], four["obs_sorted"], rtol=0, atol=0)
    # The preferences agree to 1e-7 (measured 1.3e-8); alpha, whose system is regularised only by sigma^2 in the
    # directions the samples do not pin down, differs by about 1e-6 with the order of the sums.
    psi1, psi4 = np.array(one["psi"]), np.array(four["psi"])
    scale = np.abs(psi1).max()
    assert scale > 0
    np.testing.assert_allclose(psi4, psi1, rtol=0, atol=1e-7 * scale)
    alpha1, alpha4 = np.array(one["alpha"]), np.array(four["alpha"])
    np.testing.assert_allclose(alpha4, alpha1, rtol=0, atol=1e-4 * np.abs(alpha1).max())
    np.testing.assert_allclose(four["returns"], one["returns"], rtol=1e-5)


def test_sharded_store_stays_split(sharded_vs_single):
    """The store comes out of the jitted iteration split over the 4 devices, and the iteration
    was not traced again after the first iteration."""
    one, four, _ = sharded_vs_single
    assert "'data'" in four["sharding"] and "'data'" not in one["sharding"], four["sharding"]
    assert four["traces"][0] == four["traces"][-1] >= 1 and len(four["traces"]) == 3


def test_sharded_iteration_with_the_kept_inverse(sharded_vs_single):
    """``run.gram_inverse`` on the mesh: the same dictionaries and preferences as the one-device
    learner without it (products with the inverse instead of solves: rounding only), and the
    inverse it keeps is the factor's."""
    import numpy as np

    one, _, inv = sharded_vs_single
    assert one["inv_err"] is None and inv["inv_err"] < 1e-9
    assert inv["count"] == one["count"] and inv["samples"] == one["samples"]
    psi1, psi = np.array(one["psi"]), np.array(inv["psi"])
    np.testing.assert_allclose(psi, psi1, rtol=0, atol=1e-7 * np.abs(psi1).max())
    np.testing.assert_allclose(inv["returns"], one["returns"], rtol=1e-5)


def test_devices_config_checks(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('[env]\nname = "arm"\nnum_joints = 2\n[kdpp]\nnum_trajectories = 6\n'
                    'steps_per_trajectory = 5\ndictionary_capacity = 64\n')
    with pytest.raises(ConfigError, match="multiple of run.devices"):
        load_config(path, ["run.devices=4"])
    with pytest.raises(ConfigError, match="run.devices must be >= 0"):
        load_config(path, ["run.devices=-1"])
    from kdpp_jax.train import build_mesh

    assert build_mesh(load_config(path, ["run.devices=1"])) is None
    with pytest.raises(ConfigError, match="visible"):
        build_mesh(load_config(path, ["run.devices=3"]))
