"""Does the learned greedy policy hold at the goal? Per seed of an arm run's newest checkpoint.

For every stored state inside the success region (the arm's reward at the state above
``success_reward``: the end effector within 3.2 cm of the target), Psi(s, .) of the checkpoint's
dictionary and weights is evaluated and compared across actions:

* ``hold_greedy``: states where a hold action (all increments 0) attains the maximum of Psi;
* ``moves_above_hold``: the median number of actions whose preference is above hold's;
* ``gap_over_spread``: the median of (max Psi - Psi(hold)) / (max Psi - min Psi), 0 when hold is
  greedy, 1 when it is the worst action.

And what the greedy action does, from the arm's own step (``env.next_angles``, exact):

* ``hold_best_one_step``: states where no action reaches a higher reward in one step than hold
  (the reward now). On a redundant arm this is rare: some joint's move almost always brings the
  end effector closer, so an exact Q need not make hold greedy away from the target's centre;
* ``greedy_still``: states where the greedy action leaves the angles unchanged: hold, or a move
  that pushes a joint already at its limit (clipped, so in effect a hold);
* ``greedy_stays``: states where the greedy action's next state is still inside the region;
* ``greedy_closer``: states where the greedy action does not lower the reward;
* ``random_still``, ``random_stays``, ``random_closer``: the same counts expected of a uniformly
  random action
  (the baseline for a Psi that orders the actions no better than chance near the target).

The stored angles are stepped in the rollouts' dtype (float32, as ``env.reset`` makes them): a
joint at its limit holds float32(pi/2), which a float64 step would clip to float64(pi/2), moving
it by 4e-8 rad and changing the reward by up to ~1e-6, so hold and a push against the limit would
no longer tie with the reward now as they do in a rollout.

A seed that met the criterion is frozen at success, so its row describes Psi then. Usage::

    python3 scripts/greedy_at_goal.py RUN_DIR [--json OUT.json]
    python3 scripts/greedy_at_goal.py --pool OUT.json [OUT.json ...]

``--pool`` reads rows written by ``--json`` (one or more runs) and prints the shares over all
inside states of the successful and of the failed seeds (the table in docs/results.md, "Tuning").

RUN_DIR is a ``kdpp-train`` output directory of an arm config with at least one checkpoint
(``--checkpoint-every`` other than 0).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def compare_hold(prefs: np.ndarray, holds: np.ndarray) -> dict:
    """Hold against the other actions over the rows of ``prefs`` ``(n, |A|)`` (see the module
    docstring); ``n`` may be 0."""
    n = len(prefs)
    if n == 0:
        return {"inside": 0, "hold_greedy": 0, "moves_above_hold": None, "gap_over_spread": None}
    top, bottom = prefs.max(1), prefs.min(1)
    hold = prefs[:, holds].max(1)
    spread = np.where(top > bottom, top - bottom, 1.0)
    return {
        "inside": n,
        "hold_greedy": int(np.sum(hold >= top)),
        "moves_above_hold": float(np.median(np.sum(prefs > hold[:, None], axis=1))),
        "gap_over_spread": float(np.median((top - hold) / spread)),
    }


def one_step(env, theta):
    """From each row of ``theta`` ``(n, N)``, every action's one arm step (``env.next_angles``, in
    the rollouts' dtype; module docstring): ``(after, still)``, both ``(n, |A|)``: the reward after
    the action and whether it leaves the angles unchanged."""
    import jax
    import jax.numpy as jnp

    theta = jnp.asarray(theta, env.reset(jax.random.PRNGKey(0)).obs.dtype)
    actions = jnp.arange(len(env.increments))
    nxt = jax.vmap(lambda th: jax.vmap(lambda a: env.next_angles(th, a))(actions))(theta)
    return np.asarray(env.reward(nxt)), np.asarray(jnp.all(nxt == theta[:, None, :], -1))


def compare_moves(prefs: np.ndarray, after: np.ndarray, still: np.ndarray, holds: np.ndarray,
                  success_reward: float) -> dict:
    """The greedy action's effect over the rows of ``prefs`` ``(n, |A|)``: ``after`` ``(n, |A|)``
    is the reward after each action, ``still`` whether it leaves the angles unchanged (both as
    ``one_step`` returns them), ``holds`` the hold actions' indices (module docstring).

    The reward now is read from hold's columns of ``after`` rather than computed apart: the same
    batch gives the same rounding, so "no action beats hold" and "no farther" are exact (a reward
    computed apart differs from hold's by up to ~1e-6 and breaks the ties). No rows give zeros."""
    now = after[:, holds].max(1)
    greedy = prefs.argmax(1)[:, None]
    greedy_after = np.take_along_axis(after, greedy, 1)[:, 0]
    return {
        "hold_best_one_step": int(np.sum(after.max(1) <= now)),
        "greedy_still": int(np.sum(np.take_along_axis(still, greedy, 1))),
        "greedy_stays": int(np.sum(greedy_after > success_reward)),
        "greedy_closer": int(np.sum(greedy_after >= now)),
        "random_still": float(np.sum(np.mean(still, 1))),
        "random_stays": float(np.sum(np.mean(after > success_reward, 1))),
        "random_closer": float(np.sum(np.mean(after >= now[:, None], 1))),
    }


def pool_rows(rows: list[dict]) -> dict:
    """Shares of the inside states over the successful (``"succeeded"``) and the failed
    (``"failed"``) seeds of ``rows``: ``inside`` (a count), then ``hold_best_one_step``,
    ``greedy_still``, ``random_still``, ``greedy_stays``, ``random_stays``, ``greedy_closer``,
    ``random_closer`` as fractions (None where no state is inside)."""
    keys = ("hold_best_one_step", "greedy_still", "random_still", "greedy_stays", "random_stays",
            "greedy_closer", "random_closer")
    out = {}
    for name, ok in (("succeeded", True), ("failed", False)):
        group = [r for r in rows if (r["success_at"] is not None) == ok]
        n = sum(r["inside"] for r in group)
        out[name] = {"seeds": len(group), "inside": n}
        out[name].update({k: (sum(r[k] for r in group) / n if n else None) for k in keys})
    return out


def load_kdpp_checkpoint(run_dir):
    """``(config, learner, checkpoint)`` of the newest checkpoint of a KDPP run directory, its
    seeds stacked; raises ``ConfigError`` (one line) for a directory that is not one, has no
    checkpoint, or ran another algorithm."""
    from kdpp_jax.checkpoint import list_checkpoints, load_latest_checkpoint
    from kdpp_jax.config import ConfigError, config_from_dict
    from kdpp_jax.train import build_learner, stack_states

    run_dir = Path(run_dir)
    if not (run_dir / "config.json").is_file():
        raise ConfigError(f"{run_dir} has no config.json (not a kdpp-train run directory)")
    if not list_checkpoints(run_dir):
        raise ConfigError(f"{run_dir} has no checkpoint (run kdpp-train with --checkpoint-every > 0)")
    cfg = config_from_dict(json.loads((run_dir / "config.json").read_text()))
    if cfg.algo.name != "kdpp":
        raise ConfigError(f"algo.name = {cfg.algo.name!r}: this reads KDPP checkpoints only")
    learner = build_learner(cfg)
    template = stack_states([learner.init()] * cfg.run.seeds)
    return cfg, learner, load_latest_checkpoint(run_dir, template, cfg.to_dict(), force=True)


def greedy_at_goal(run_dir) -> list[dict]:
    """One row per seed of the newest checkpoint in ``run_dir`` (module docstring)."""
    import jax

    from kdpp_jax.config import ConfigError

    cfg, learner, ck = load_kdpp_checkpoint(run_dir)
    env = learner.env
    if not hasattr(env, "hold_actions"):
        raise ConfigError(f"env {cfg.env['name']!r} has no hold action (the arm has)")
    holds = env.hold_actions
    rows = []
    for k in range(cfg.run.seeds):
        s = jax.tree_util.tree_map(lambda x, k=k: x[k], ck.state)
        count = int(s.samples.count)
        obs = s.samples.obs[:count]
        inside = obs[np.asarray(env.reward(env.angles(obs))) > env.success_reward]
        prefs = learner.preferences_fn(s.dictionary, s.alpha, s.hyper.kernel)
        if len(inside):
            p = np.asarray(prefs(inside))
            after, still = one_step(env, env.angles(inside))
        else:
            p = np.zeros((0, len(env.action_codes)))
            after, still = p, p.astype(bool)
        row = {"seed": k, "success_at": ck.success_at[k], "stored": count}
        row.update(compare_hold(p, holds))
        row.update(compare_moves(p, after, still, holds, env.success_reward))
        rows.append(row)
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_dir", nargs="?")
    p.add_argument("--json", help="also write the rows here")
    p.add_argument("--pool", nargs="+", metavar="JSON", help="pool rows written by --json")
    args = p.parse_args(argv)
    if args.pool:
        rows = sum((json.loads(Path(f).read_text()) for f in args.pool), [])
        def pct(v):
            return "-" if v is None else f"{v:.0%}"

        print("| seeds | count | states inside | hold best in one step | greedy leaves the arm "
              "still (random action) | greedy stays inside (random action) | greedy not farther "
              "(random action) |")
        print("| --- | --- | --- | --- | --- | --- | --- |")
        for name, g in pool_rows(rows).items():
            print(f"| {name} | {g['seeds']} | {g['inside']} | {pct(g['hold_best_one_step'])} | "
                  + " | ".join(f"{pct(g['greedy_' + k])} ({pct(g['random_' + k])})"
                               for k in ("still", "stays", "closer")) + " |")
        return 0
    if args.run_dir is None:
        p.error("RUN_DIR or --pool is needed")
    from kdpp_jax.config import ConfigError

    try:
        rows = greedy_at_goal(args.run_dir)
    except ConfigError as e:
        print(f"greedy_at_goal: {e}", file=sys.stderr)
        return 2
    print("| seed | success at | stored states | inside the success region | hold greedy "
          "| moves above hold, median | gap / spread, median | hold best in one step "
          "| greedy leaves the arm still (random action) | greedy stays inside (random action) "
          "| greedy not farther (random action) |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    def fmt(v):
        return "-" if v is None else (f"{v:.3g}" if isinstance(v, float) else str(v))

    for r in rows:
        cells = [fmt(r[k]) for k in ("seed", "success_at", "stored", "inside", "hold_greedy",
                                     "moves_above_hold", "gap_over_spread", "hold_best_one_step")]
        cells += [f"{r['greedy_' + k]} ({r['random_' + k]:.0f})"
                  for k in ("still", "stays", "closer")]
        print("| " + " | ".join(cells) + " |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
