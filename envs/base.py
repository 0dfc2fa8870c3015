"""The environment protocol shared by every task in :mod:`envs`.

Conventions (all environments):

* An environment object holds static structure only (sizes, the action table, physical constants).
  It is never mutated; everything that changes lives in :class:`State`.
* ``reset(key) -> State`` and ``step(state, action) -> State`` are pure and jit-able; ``action`` is an
  int32 scalar index into ``action_codes``.
* ``action_codes`` is a ``(num_actions, action_dim)`` float array: the vector that represents each
  discrete action to a kernel (e.g. the signed joint increments of the arm).
* ``State.reward`` is the reward of the transition that produced the state (0 after ``reset``), so the
  return of a rollout is the sum of ``reward`` over its steps and the "final-state reward" is the last
  one.
* ``success(state)`` judges the final state of a greedy test rollout (the paper's stopping criterion).

This package depends on jax, numpy and mujoco only; it never imports ``kdpp_jax``.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax


class State(NamedTuple):
    """One environment state, an immutable pytree.

    Attributes:
      obs: ``(observation_size,)`` the state vector the learner sees.
      reward: scalar reward of the transition into this state (0.0 after reset).
      pipeline_state: environment-specific physics state (joint angles, ``mjx.Data``, ...).
      metrics: dict of scalar diagnostics (e.g. distance to target, cap angle).
    """

    obs: jax.Array
    reward: jax.Array
    pipeline_state: Any
    metrics: dict


class Environment:
    """Base class documenting the protocol; subclasses set the attributes in ``__init__``."""

    #: ``(num_actions, action_dim)`` kernel representation of each discrete action.
    action_codes: jax.Array
    #: length of ``State.obs``.
    observation_size: int

    @property
    def num_actions(self) -> int:
        return int(self.action_codes.shape[0])

    def reset(self, key: jax.Array) -> State:  # pragma: no cover - interface
        raise NotImplementedError

    def step(self, state: State, action: jax.Array) -> State:  # pragma: no cover - interface
        raise NotImplementedError

    def success(self, state: State) -> jax.Array:  # pragma: no cover - interface
        raise NotImplementedError
