"""How well conditioned are the grid baselines' dual systems? DPP's ``K + sigma^2 I`` and LSPI's
``K - gamma K'_pi + lambda I`` on the same stored samples, with the paper's RBFs (``peak``) and
with the unit feature scale (``algo.feature_scale``; :mod:`kdpp_jax.baselines.features`,
"Feature scale").

The samples are those of a few LSPI iterations of one seed of the config (``peak``, float64);
both scales' systems are then built on them (LSPI's with the greedy policy of Q = 0, its first
round's; the right-hand side b is the rewards for both) and compared on the host in float64: the
median diagonal, the 2-norm condition number (SVD), that condition number times float64's eps
(about 1 or more: the solution has no reliable digits in its worst direction), and the relative
residual ``|A c - b| / |b|`` of the solve. Usage::

    python3 scripts/grid_conditioning.py configs/arm40.toml --iterations 4
"""

from __future__ import annotations

import argparse
import warnings

import numpy as np


def system_figures(a: np.ndarray, b: np.ndarray) -> dict:
    """Median diagonal, condition number, condition x eps and the solve's relative residual."""
    s = np.linalg.svd(a, compute_uv=False)
    c = np.linalg.solve(a, b)
    cond = float(s[0] / s[-1])
    return {"diagonal_median": float(np.median(np.diag(a))), "condition": cond,
            "condition_x_eps": cond * float(np.finfo(np.float64).eps),
            "relative_residual": float(np.linalg.norm(a @ c - b) / np.linalg.norm(b))}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("config")
    p.add_argument("--iterations", type=int, default=4, help="LSPI iterations that gather the "
                   "samples (1000 per iteration on the arm configs; default 4)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)

    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    from kdpp_jax.baselines.lspi import dual_greedy_actions, lstdq_dual_system
    from kdpp_jax.config import load_config
    from kdpp_jax.train import build_learner

    def learner(name, scale):
        cfg = load_config(args.config, [f"algo.name='{name}'", f"algo.feature_scale='{scale}'",
                                        f"kdpp.max_iterations={args.iterations}"])
        with warnings.catch_warnings():  # the ridge warning is what this script measures
            warnings.simplefilter("ignore", RuntimeWarning)
            return build_learner(cfg)

    gatherer = learner("lspi", "peak")
    state, step = gatherer.init(), jax.jit(gatherer.iteration)
    for t in range(args.iterations):
        state, _ = step(state, jax.random.fold_in(jax.random.PRNGKey(args.seed), t))
    store = state.samples
    n = int(store.count)
    print(f"{args.config}: {n} stored samples from {args.iterations} LSPI iterations (seed "
          f"{args.seed}), float64")
    for scale in ("peak", "unit"):
        dpp, lspi = learner("dpp", scale), learner("lspi", scale)
        kern = lspi.state_kernel(store)
        k = np.asarray(kern(store.obs[:n]))[:, :n] * np.asarray(
            lspi.action_table)[np.asarray(store.action[:n])][:, np.asarray(store.action[:n])]
        sigma2 = float(dpp.config.sigma) ** 2
        rows = {"DPP K + sigma^2 I": system_figures(k + sigma2 * np.eye(n),
                                                    np.asarray(store.reward[:n]))}
        c = jnp.zeros((store.capacity,), jnp.float64)  # one LSPI round from Q = 0, as its first
        system, rhs, _ = lstdq_dual_system(store, kern, lspi.action_table,
                                           dual_greedy_actions(kern, store, c, lspi.action_table),
                                           lspi.config.gamma, lspi.algo.ridge,
                                           lspi.config.chunk_size)
        rows["LSPI K - gamma K'_pi + lambda I"] = system_figures(
            np.asarray(system)[:n, :n], np.asarray(rhs)[:n])
        for what, f in rows.items():
            print(f"  {scale:4s} {what:32s} diagonal {f['diagonal_median']:.3g}  condition "
                  f"{f['condition']:.3g} (x eps {f['condition_x_eps']:.2g})  relative residual "
                  f"{f['relative_residual']:.2g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
