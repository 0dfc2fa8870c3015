"""Batched rollouts: ``vmap`` over trajectories, ``lax.scan`` over time.

The learner talks to an environment only through the protocol of ``reset(key) -> State``,
``step(state, action) -> State``, ``action_codes`` and ``success(state)``, where a State carries
``obs``, ``reward`` (of the transition into it) and ``metrics``.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp


class Transitions(NamedTuple):
    obs: jax.Array  # (..., ds) s
    action: jax.Array  # (...,) int32 a
    reward: jax.Array  # (...,) r
    next_obs: jax.Array  # (..., ds) s'


Policy = Callable[[jax.Array, jax.Array], jax.Array]  # (key, obs (ds,)) -> action int32


def rollout(env: Any, policy: Policy, key: jax.Array, num_trajectories: int, num_steps: int,
            with_success: bool = False):
    """Runs ``num_trajectories`` trajectories of ``num_steps`` steps.

    Returns:
      ``(transitions, metrics, final_state)``: ``Transitions`` with leading shape
      ``(num_trajectories, num_steps)``, the per-step env metrics of the states reached (a dict of
      ``(num_trajectories, num_steps)`` arrays; with ``with_success`` also ``"success"``, the
      env's criterion at every state reached) and the final env states (leading axis
      ``num_trajectories``).
    """
    return rollout_from_keys(env, policy, jax.random.split(key, num_trajectories), num_steps,
                             with_success)


def rollout_from_keys(env: Any, policy: Policy, keys: jax.Array, num_steps: int,
                      with_success: bool = False):
    """:func:`rollout` with one PRNG key per trajectory, ``keys (I, 2)``: trajectory i depends on
    ``keys[i]`` only, so the trajectories can be split across devices and give the same result."""

    def one_trajectory(key):
        reset_key, policy_key = jax.random.split(key)

        def step(state, k):
            action = policy(k, state.obs).astype(jnp.int32)
            nxt = env.step(state, action)
            metrics = dict(nxt.metrics, success=env.success(nxt)) if with_success else nxt.metrics
            return nxt, (Transitions(state.obs, action, nxt.reward, nxt.obs), metrics)

        final, (transitions, metrics) = jax.lax.scan(
            step, env.reset(reset_key), jax.random.split(policy_key, num_steps))
        return transitions, metrics, final

    return jax.vmap(one_trajectory)(keys)


#: how Eq. 20's temperature follows the iteration t (:func:`exploration_temperature`)
EXPLORE_SCHEDULES = ("constant", "per_update")


def exploration_temperature(eta_explore, iteration, schedule: str = "constant"):
    """The inverse temperature of Eq. 20's soft-max at iteration t = ``iteration``: 0 at t = 0
    (the uniform policy of Algorithm 1 line 4), then

    * ``"constant"``: ``eta_explore``, Eq. 20 as written;
    * ``"per_update"``: ``eta_explore / t``. Psi_t has had t DPP updates, and its action gaps grow
      by about the advantage with each (Psi_t ~ t A), so a constant temperature sharpens the
      exploring soft-max as t grows until every exploring trajectory follows the greedy path.
      Dividing by t keeps the logits on the advantage's scale: exploration stays at its t = 1
      level.

    Decision (README, "Exploration temperature"): the paper gives eta_explore as a constant and
    no schedule; "constant" is the default."""
    if schedule not in EXPLORE_SCHEDULES:
        raise ValueError(f"unknown exploration schedule {schedule!r}; one of "
                         f"{', '.join(map(repr, EXPLORE_SCHEDULES))}")
    eta = jnp.asarray(eta_explore)
    t = jnp.asarray(iteration)
    if schedule == "per_update":
        eta = eta / jnp.maximum(t, 1).astype(eta.dtype)
    return jnp.where(t == 0, jnp.zeros_like(eta), eta)


def softmax_policy(preferences_fn: Callable, eta) -> Policy:
    """Soft-max exploration policy of Eq. 20: P(a|s) proportional to exp(eta * Psi(s, a)).

    ``eta = 0`` gives the uniform random policy (Algorithm 1 line 4)."""

    def policy(key, obs):
        return jax.random.categorical(key, eta * preferences_fn(obs[None])[0])

    return policy


def greedy_policy(preferences_fn: Callable) -> Policy:
    """The greedy policy argmax_a Psi(s, a) used by the test rollout."""

    def policy(key, obs):
        del key
        return jnp.argmax(preferences_fn(obs[None])[0])

    return policy


def greedy_test_rollout(env: Any, preferences_fn: Callable, steps: int):
    """The greedy test rollout from the env's reset: ``(transitions, step metrics, final state)``
    of the one trajectory. The step metrics include ``"success"``, the criterion at every step, so
    a run can tell a policy that reached the goal and left it from one that never reached it."""
    key = jax.random.PRNGKey(0)  # the greedy policy and the paper's resets are deterministic
    out = rollout(env, greedy_policy(preferences_fn), key, 1, steps, with_success=True)
    return jax.tree_util.tree_map(lambda x: x[0], out)
