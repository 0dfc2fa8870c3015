"""The N-DOF planar arm reaching task of Section IV-A.

State: joint angles theta in [-pi/2, pi/2] (``obs``, shape ``(N,)``), all 0 at the start. Links of
length 1/N m from a base at (0, 0); the end effector is at sum_i (1/N)(cos, sin)(theta_1 + ... +
theta_i). Reward of a transition: ``-1000 * |p_end - target|^2`` at the new state, target (0.6830, 0).
Success (the paper's stopping criterion): the reward of the final state of the greedy test rollout
is above -1, i.e. the end effector within sqrt(1e-3) ~= 3.2 cm of the target.

Actions: each joint moves by +0.0875 rad, -0.0875 rad or holds (then clipped to the joint range).

* ``action_set="product"``: every combination, 3^N actions (the paper's choice at N = 4: 81).
* ``action_set="single"``: one joint moves per step. The paper counts this as 3 x N actions; the N
  "hold" actions in that count are one and the same transition and one and the same kernel point
  (action code 0), so duplicating them would only over-weight holding in the soft-max operator and
  in exploration. We keep one hold: 2N + 1 distinct actions (21 at N = 10, 41 at N = 20).
* ``action_set="single_3n"``: the same moves as the paper counts them, 3 x N actions (decrease,
  hold, increase of each joint in turn, 30 at N = 10), so hold appears N times. Under a soft-max
  (exploration, Eq. 20, and the DPP operator, Eq. 6) hold then weighs N times a move: the
  exploring arm holds about a third of the time instead of 1/(2N + 1), and the operator's
  continuation from a state near the target stays near it. This is a reading of the paper's
  count, offered because the greedy policy with one hold passes through the target without
  stopping; the N holds share one transition and one kernel point. Measured at 10 DOF with 10 x 50
  samples (docs/results.md, "Tuning"): 14 of 30 seeds against 18 of 30 with one hold, and hold
  still never greedy at the stored states inside the success radius, so the configs keep one.
* ``action_set="auto"`` (default): product for N <= 4, single otherwise, as in the paper.

``task_space_weight`` (w, rad per metre; default 0, the paper's state): w > 0 appends the end
effector's position times w to the observation, ``obs = [theta, w * p_end]`` (N + 2 numbers).
The state kernel exp(-|d obs|^2 / (2 l_s^2)) is then the joint-space RBF times a task-space RBF
of length l_s / w metres. Why: the reward depends on theta only through p_end, and at 20 DOF a
joint-space kernel wide enough to generalise (l_s = 3.4 rad) cannot tell apart configurations
whose end effectors lie centimetres apart, inside and outside the 3.2 cm success radius; the
greedy policy's failure there (docs/results.md, "Tuning") is that lack of resolution near the
target. The added term is a kernel choice, not a new signal: p_end is a fixed function of theta.
Measured at 20 DOF (w = 34, l_s = 3.4: 0.1 m, about three success radii; docs/results.md,
"Tuning"): the criterion met in 30 of 30 seeds over three sets against 11 of 30 with w = 0; at
40 DOF (w = 47.4, l_s = 4.74, the same 0.1 m) 10 of 10 against 3 of 10.
``angles(obs)`` recovers theta from either observation, so the state keeps no second copy of it
(``pipeline_state`` is ``()``): a rollout carries and writes N numbers less per step (at 100 DOF
and batch 16384 on the 2-core Intel Xeon CPU, 9.8e5 against 8.9e5 env steps/s, the same
trajectories bit for bit).

``action_codes`` are what the kernel sees of an action (``increments`` are what the step does):

* ``action_coding="signed"`` (default): the signed increments in units of the step, {-1, 0, 1}^N.
  Hold (code 0) is the centroid of the codes, nearer to every move than the moves are to each
  other, so a wide action kernel makes Psi(s, hold) nearly the average of Psi(s, moves); with an
  affine Psi(s, .) it can never be the maximum.
* ``action_coding="per_joint"``: each joint's choice (decrease, hold, increase) one-hot, 3N
  numbers. Hold is still nearer to every move (sqrt 2) than moves of two joints are (2).
* ``action_coding="one_hot"``: the action index one-hot, A numbers: every action is sqrt 2 from
  every other, so the kernel treats hold like any move.

Measured at 10 DOF (docs/results.md, "Tuning"): with signed and per-joint codes the greedy policy
never chose hold anywhere in the stored states of any seed.
"""

from __future__ import annotations

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np

from envs.base import Environment, State


def arm_action_codes(num_joints: int, action_set: str) -> np.ndarray:
    """``(num_actions, N)`` action table in {-1, 0, 1}; see the module docstring."""
    if action_set == "product":
        return np.array(list(itertools.product((-1.0, 0.0, 1.0), repeat=num_joints)), np.float32)
    if action_set == "single":
        codes = [np.zeros(num_joints, np.float32)]
        for j in range(num_joints):
            for sign in (-1.0, 1.0):
                c = np.zeros(num_joints, np.float32)
                c[j] = sign
                codes.append(c)
        return np.stack(codes)
    if action_set == "single_3n":
        codes = np.zeros((3 * num_joints, num_joints), np.float32)
        for j in range(num_joints):
            codes[3 * j:3 * j + 3, j] = (-1.0, 0.0, 1.0)
        return codes
    raise ValueError(
        f"action_set must be 'product', 'single', 'single_3n' or 'auto', got {action_set!r}")


ACTION_CODINGS = ("signed", "per_joint", "one_hot")


def kernel_action_codes(increments: np.ndarray, coding: str) -> np.ndarray:
    """The kernel's codes for an ``(A, N)`` increment table in {-1, 0, 1} (module docstring):
    ``signed`` ``(A, N)``, ``per_joint`` ``(A, 3N)``, ``one_hot`` ``(A, U)`` for U distinct moves
    (U = A but for ``single_3n``)."""
    inc = np.asarray(increments, np.float32)
    if coding == "signed":
        return inc
    if coding == "per_joint":
        return np.eye(3, dtype=np.float32)[(inc + 1).astype(int)].reshape(inc.shape[0], -1)
    if coding == "one_hot":  # one code per distinct move: repeated holds share one
        _, first, inverse = np.unique(inc, axis=0, return_index=True, return_inverse=True)
        rank = np.argsort(np.argsort(first))  # number distinct moves in table order
        return np.eye(len(first), dtype=np.float32)[rank[inverse.reshape(-1)]]
    raise ValueError(f"action_coding must be one of {ACTION_CODINGS}, got {coding!r}")


def end_effector(theta: jax.Array) -> jax.Array:
    """Planar forward kinematics with equal links summing to 1 m, ``(..., N) -> (..., 2)``."""
    return end_effector_of_cumulative(jnp.cumsum(theta, axis=-1))


def end_effector_of_cumulative(cumulative: jax.Array) -> jax.Array:
    """:func:`end_effector` from the cumulative angles ``theta_1 + ... + theta_k``, ``(..., N)``."""
    link = 1.0 / cumulative.shape[-1]
    return jnp.stack(
        [link * jnp.sum(jnp.cos(cumulative), -1), link * jnp.sum(jnp.sin(cumulative), -1)], -1
    )


class PlanarArm(Environment):
    """N-DOF planar arm (static structure only; see the module docstring).

    ``observation_bounds``: ``(low, high)``, two ``(N,)`` float arrays, -/+ ``joint_limit``: the
    range the joint angles are clipped to (the RBF grid of the DPP and LSPI baselines spans it).
    """

    def __init__(
        self,
        num_joints: int = 4,
        target=(0.6830, 0.0),
        step_size: float = 0.0875,
        action_set: str = "auto",
        reward_scale: float = 1000.0,
        success_reward: float = -1.0,
        joint_limit: float = math.pi / 2,
        action_coding: str = "signed",
        task_space_weight: float = 0.0,
    ):
        if num_joints < 1:
            raise ValueError(f"num_joints must be >= 1, got {num_joints}")
        if action_set == "auto":
            action_set = "product" if num_joints <= 4 else "single"
        if action_set == "product" and num_joints > 8:
            raise ValueError(f"action_set='product' with {num_joints} joints gives 3^{num_joints} actions")
        if not (math.isfinite(task_space_weight) and task_space_weight >= 0.0):
            raise ValueError(f"task_space_weight must be finite and >= 0, got {task_space_weight}")
        if len(target) != 2:
            raise ValueError(f"target must be a planar point (x, y), got {target!r}")
        self.num_joints = num_joints
        self.action_set = action_set
        self.target = jnp.asarray(target, jnp.float32)
        self.step_size = float(step_size)
        self.reward_scale = float(reward_scale)
        self.success_reward = float(success_reward)
        self.joint_limit = float(joint_limit)
        increments = arm_action_codes(num_joints, action_set)
        self.action_codes = jnp.asarray(kernel_action_codes(increments, action_coding))
        self.action_coding = action_coding
        self.increments = jnp.asarray(increments)
        self.task_space_weight = float(task_space_weight)
        low = np.full(num_joints, -self.joint_limit)
        if self.task_space_weight > 0.0:  # the end effector lies in [-1, 1]^2 (links sum to 1 m)
            low = np.concatenate([low, np.full(2, -self.task_space_weight)])
        self.observation_size = low.shape[0]
        self.observation_bounds = (low, -low)

    @property
    def hold_actions(self) -> np.ndarray:
        """Indices of the actions that move no joint (one, or N with ``single_3n``)."""
        return np.flatnonzero(np.all(np.asarray(self.increments) == 0, axis=1))

    def reward(self, theta: jax.Array) -> jax.Array:
        d = end_effector(theta) - self.target
        return -self.reward_scale * jnp.sum(d * d, axis=-1)

    def observation(self, theta: jax.Array) -> jax.Array:
        """What the learner sees of ``theta`` ``(..., N)``: theta, or ``[theta, w * p_end]``."""
        if self.task_space_weight == 0.0:
            return theta
        return jnp.concatenate([theta, self.task_space_weight * end_effector(theta)], -1)

    def angles(self, obs: jax.Array) -> jax.Array:
        """The joint angles ``(..., N)`` inside an observation (the inverse of ``observation``)."""
        return obs[..., :self.num_joints]

    def _state(self, theta, reward) -> State:
        dist = jnp.linalg.norm(end_effector(theta) - self.target)
        return State(obs=self.observation(theta), reward=reward, pipeline_state=(),
                     metrics={"distance": dist})

    def reset(self, key: jax.Array) -> State:
        del key  # the paper starts every rollout at theta = 0
        theta = jnp.zeros((self.num_joints,), jnp.float32)
        return self._state(theta, jnp.zeros((), jnp.float32))

    def next_angles(self, theta: jax.Array, action: jax.Array) -> jax.Array:
        """The joint angles one step of ``action`` leads to from ``theta`` (clipped to the limits)."""
        delta = self.step_size * self.increments[action]
        return jnp.clip(theta + delta, -self.joint_limit, self.joint_limit)

    def step(self, state: State, action: jax.Array) -> State:
        theta = self.next_angles(self.angles(state.obs), action)
        return self._state(theta, self.reward(theta))

    def success(self, state: State) -> jax.Array:
        return state.reward > self.success_reward
