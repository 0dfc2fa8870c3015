"""Approximate action preferences Psi(s, a) = sum_m alpha_m k([s, a], x~_m) (Eq. 12).

Because the kernel is a product of a state and an action factor, the preferences of every action at
once factor exactly:

    Psi(s, .) = K_s(s, D_s) @ (alpha * K_a(A, D_a))^T          (N, M) @ (M, |A|) -> (N, |A|)

so the cost is one state Gram matrix and one matmul; the ``(N * |A|) x M`` kernel between every
(state, action) pair and the dictionary is never materialised. :func:`action_preferences_direct`
evaluates the kernel on concatenated [s, a] vectors and is kept only as a reference and benchmark
baseline.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from kdpp_jax.dictionary import Dictionary
from kdpp_jax.kernels import HIGHEST, KernelParams, action_gram, product_gram, state_gram


class ActionWeights(NamedTuple):
    """``alpha * K_a(A, D_a)``: the action factor folded into the dual weights, ``(|A|, C)``."""

    weights: jax.Array


def action_weights(d: Dictionary, alpha, action_codes, params: KernelParams, precision=HIGHEST):
    """Precomputes ``(alpha * mask) * K_a(A, D_a)`` once per policy, ``(|A|, C)``."""
    ka = action_gram(action_codes, d.actions, params, precision)  # (A, C)
    return ActionWeights(ka * jnp.where(d.mask, alpha, 0.0)[None, :])


def preferences_from_weights(states, d: Dictionary, w: ActionWeights, params, precision=HIGHEST):
    """All-action preferences of a batch of states, ``(N, ds) -> (N, |A|)``."""
    ks = state_gram(states, d.states, params, precision)  # (N, C)
    return jnp.matmul(ks, w.weights.T, precision=precision)


def action_preferences(states, d: Dictionary, alpha, action_codes, params, precision=HIGHEST):
    """Psi(s, a) for every state in ``states (N, ds)`` and every action, ``(N, |A|)`` (factored)."""
    w = action_weights(d, alpha, action_codes, params, precision)
    return preferences_from_weights(states, d, w, params, precision)


def action_preferences_direct(states, d: Dictionary, alpha, action_codes, params, precision=HIGHEST):
    """Reference: the kernel on every concatenated [s, a] point, ``(N, |A|)``. O(N |A| M) memory."""
    n, a = states.shape[0], action_codes.shape[0]
    s_rep = jnp.repeat(states, a, axis=0)  # (N*A, ds)
    a_rep = jnp.tile(action_codes, (n, 1))  # (N*A, da)
    k = product_gram(s_rep, a_rep, d.states, d.actions, params, precision)
    psi = jnp.matmul(k, jnp.where(d.mask, alpha, 0.0), precision=precision)
    return psi.reshape(n, a)


def action_preferences_streamed(states, d: Dictionary, alpha, action_codes, params, chunk: int,
                                precision=HIGHEST):
    """:func:`action_preferences` for a large batch, ``chunk`` states at a time (``lax.map``), so
    memory is O(chunk x C + C x |A|) rather than O(N x C). ``N`` is padded to whole chunks."""
    n = states.shape[0]
    pad = -n % chunk
    padded = jnp.concatenate([states, jnp.zeros((pad, states.shape[1]), states.dtype)])
    w = action_weights(d, alpha, action_codes, params, precision)
    out = jax.lax.map(lambda s: preferences_from_weights(s, d, w, params, precision),
                      padded.reshape(-1, chunk, states.shape[1]))
    return out.reshape(-1, out.shape[-1])[:n]
