"""The DPP recursion pieces: the Boltzmann soft-max operator (Eq. 7) and the DPP target (Eq. 9).

Shapes: preferences are ``(..., num_actions)``; the operator reduces the last axis.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def boltzmann_softmax(psi: jax.Array, eta) -> jax.Array:
    """Boltzmann soft-max operator M_eta (Eq. 7): ``sum_a softmax(eta * psi)_a * psi_a``.

    Stable for any ``eta * |psi|``: the soft-max weights subtract the row maximum before the
    exponential, so nothing overflows. ``eta -> 0`` gives the mean over actions, ``eta -> inf`` the
    maximum.

    Args:
      psi: ``(..., A)`` action preferences.
      eta: inverse temperature (scalar, >= 0).
    Returns:
      ``(...)`` the soft-max of each row.
    """
    weights = jax.nn.softmax(eta * psi, axis=-1)
    return jnp.sum(weights * psi, axis=-1)


def boltzmann_entropy(psi: jax.Array, eta) -> jax.Array:
    """Entropy of the soft-max policy ``softmax(eta * psi)`` over the last axis, over ``log A``.

    1 means M_eta (Eq. 7) is the mean over actions (the targets evaluate a uniformly random
    policy); 0 means it is the maximum (value iteration). It tells whether ``eta`` suits the
    scale of Psi, which the paper's single value (1e-4) cannot for every reward scale.

    Args:
      psi: ``(..., A)`` action preferences.
      eta: inverse temperature (scalar, >= 0).
    Returns:
      ``(...)`` normalised entropies in [0, 1].
    """
    logp = jax.nn.log_softmax(eta * psi, axis=-1)
    return -jnp.sum(jnp.exp(logp) * logp, axis=-1) / jnp.log(psi.shape[-1])


def dpp_target(psi_sa, psi_s, psi_next, reward, gamma, eta) -> jax.Array:
    """Empirical DPP operator O Psi (Eq. 9) for a batch of transitions (s, a, r, s').

    ``O Psi(s, a) = Psi(s, a) + r + gamma * M_eta Psi(s') - M_eta Psi(s)``.

    Args:
      psi_sa: ``(N,)`` preference of the action taken, Psi(s_n, a_n).
      psi_s: ``(N, A)`` preferences of every action at s_n.
      psi_next: ``(N, A)`` preferences of every action at s'_n.
      reward: ``(N,)`` rewards r_n.
      gamma: discount factor.
      eta: soft-max inverse temperature of the operator.
    Returns:
      ``(N,)`` regression targets.
    """
    return (
        psi_sa
        + reward
        + gamma * boltzmann_softmax(psi_next, eta)
        - boltzmann_softmax(psi_s, eta)
    )


def entropy_sample(obs: jax.Array, size: int = 512) -> jax.Array:
    """Every k-th of ``obs (n, ds)``, at most about ``size`` rows (n is static): the states at
    which the learners report :func:`boltzmann_entropy`, so the metric costs a bounded number of
    preference evaluations whatever the batch."""
    return obs[:: max(1, obs.shape[0] // size)]
