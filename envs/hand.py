"""MJX environment: two PAM-driven Shadow-hand fingers unscrewing a bottle cap (Cui et al. 2016, V).

The model (geometry, muscles, cap, all physical constants) is built in :mod:`envs.hand_model`; this
module wraps it in the :mod:`envs.base` protocol.

State (24-D, as in the paper)
-----------------------------
For each of the six joints, in the order of :data:`envs.hand_model.JOINT_NAMES`
(``ff_abd, ff_mcp, ff_pip, th_abd, th_mcp, th_ip``), four numbers ``[theta, theta_dot, P1, P2]``,
scaled so that the components are of comparable size for the learner's isotropic Gaussian kernel
(standard deviations over random valve commands: angles 0.08-0.14, velocities 0.11-0.23,
pressures 0.31-0.35):

* ``theta``      the joint angle in rad (unscaled; the grip joints stay within +-0.3 rad except when
                 a pad slides past the cap, the flexion joints within about +-0.2 rad);
* ``theta_dot``  the joint velocity divided by :attr:`PamHand.velocity_scale` = 1 rad/s (at the end
                 of an action the joints are close to their equilibrium: under random valve commands
                 the median end-of-action speed is ~0.005 rad/s, the 90th percentile ~0.2 rad/s, the
                 99th ~0.7 rad/s and the maximum ~3.3 rad/s);
* ``P1, P2``     the flexor and extensor pressures divided by ``p_max`` (so in [0, 1]).

The cap's angle is not part of the state (the paper's 24 dimensions are the hand's); the cap is
axisymmetric and its friction loss keeps it still between strokes, so its angle does not influence
the hand's dynamics.

Actions
-------
Valve command ``u`` in {-1 release, 0 keep, 1 fill} per muscle, 12 in all ``(u1, u2)`` per joint.
Only one joint per finger may get a non-zero ``(u1, u2)`` in a step: 3 joints x 8 non-zero pairs +
the all-zero command = 25 per finger, 25 x 25 = 625 actions.  Action ``a = 25 * a_ff + a_th``; a
finger's index is 0 for "all keep" and ``1 + 8 * joint + k`` for the k-th non-zero pair of
:data:`VALVE_PAIRS`.  ``action_codes[a]`` is the 12-vector of commands (the kernel's
representation); the valve sets the muscle's pressure rate to ``u * fill_rate`` for the whole 0.25 s
action (50 physics steps of 5 ms, ``jax.lax.scan``-ned inside :meth:`PamHand.step`).

Reward and success
------------------
The paper's test return is ``R_test = 1000 x (Y_start - Y_end)``, the marker's displacement, and it
stops learning at ``R_test >= 1800``, "when the cap is unscrewed more than 120 degrees".  Here the
marker's displacement is its signed arc length along the rim (positive = counter-clockwise seen from
above = unscrewing) measured in units of :attr:`PamHand.displacement_unit`
``= cap_radius * (2 pi / 3) / 1.8`` (17.45 mm for the 15 mm cap), the unit that makes 120 degrees of
cap rotation a displacement of exactly 1.8, i.e. ``R_test = 1800``.  The reward of a step is
``1000 x`` the marker's displacement during that step (from the marker site's positions before and
after it), so a rollout's return telescopes to ``1000 x`` its total displacement.
:meth:`PamHand.success` is true once the cap has turned more than 120 degrees.

Precision
---------
``dtype="float32"`` (default) or ``"float64"``; the latter must be constructed and used with x64
enabled (``with jax.enable_x64(True): ...``).
"""

from __future__ import annotations

import contextlib
import io
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

# MJX prints a notice about its optional Warp backend on import; it is not an error here.
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx

from envs.base import Environment, State
from envs.hand_model import ACTUATOR_NAMES, JOINT_NAMES, HandConstants, build_model

#: The 8 non-zero valve pairs (u1, u2) of one joint, in action-table order.
VALVE_PAIRS: tuple[tuple[int, int], ...] = tuple(
    (u1, u2) for u1 in (-1, 0, 1) for u2 in (-1, 0, 1) if (u1, u2) != (0, 0)
)
#: Per-finger joint names accepted by :func:`action_index` (position = joint index in the finger).
FINGER_JOINTS = {"ff": ("abd", "mcp", "pip"), "th": ("abd", "mcp", "ip")}
ACTIONS_PER_FINGER = 1 + 3 * len(VALVE_PAIRS)  # 25
NUM_ACTIONS = ACTIONS_PER_FINGER**2  # 625
#: The paper's success threshold on the cap's rotation (rad) and on the test return.
SUCCESS_ANGLE = 2.0 * math.pi / 3.0
SUCCESS_RETURN = 1800.0


def _finger_code_table() -> np.ndarray:
    """(25, 6) valve commands of one finger's three joints (u1, u2 per joint)."""
    table = np.zeros((ACTIONS_PER_FINGER, 6), np.float32)
    for joint in range(3):
        for k, (u1, u2) in enumerate(VALVE_PAIRS):
            table[1 + len(VALVE_PAIRS) * joint + k, 2 * joint : 2 * joint + 2] = (u1, u2)
    return table


def action_code_table() -> np.ndarray:
    """(625, 12) valve commands: row ``25 * a_ff + a_th`` = [first finger's 6, thumb's 6]."""
    f = _finger_code_table()
    return np.concatenate(
        [np.repeat(f, ACTIONS_PER_FINGER, axis=0), np.tile(f, (ACTIONS_PER_FINGER, 1))], axis=1
    )


def _finger_index(finger: str, command) -> int:
    if command is None:
        return 0
    joint, u1, u2 = command
    if isinstance(joint, str):
        joint = FINGER_JOINTS[finger].index(joint)
    if not 0 <= int(joint) < 3:
        raise ValueError(f"joint index must be 0, 1 or 2, got {joint}")
    if (u1, u2) == (0, 0):
        return 0
    return 1 + len(VALVE_PAIRS) * int(joint) + VALVE_PAIRS.index((int(u1), int(u2)))


def action_index(ff=None, th=None) -> int:
    """Index of the action giving first finger ``ff`` and thumb ``th`` the command
    ``(joint, u1, u2)``, or ``None`` for "keep all".  ``joint`` is 0/"abd" (grip), 1/"mcp" or
    2/"pip" (first finger) / "ip" (thumb)."""
    return ACTIONS_PER_FINGER * _finger_index("ff", ff) + _finger_index("th", th)


def unscrew_script(num_cycles: int = 4) -> list[int]:
    """An open-loop action sequence that unscrews the cap: both fingers in step, each cycle being
    grip (abd fill/release), twist twice (mcp fill/release), release the grip (abd release/fill),
    return twice (mcp release/fill).  Each 6-step cycle turns the cap by about 36 degrees, so the
    default 4 cycles (24 steps) turn it by about 146 degrees (past 120 after 20 steps)."""
    grip, twist = (0, 1, -1), (1, 1, -1)
    release, back = (0, -1, 1), (1, -1, 1)
    cycle = [grip, twist, twist, release, back, back]
    return [action_index(cmd, cmd) for _ in range(num_cycles) for cmd in cycle]


class HandPipelineState(NamedTuple):
    """Physics state carried between steps.

    Attributes:
      data: the ``mjx.Data``.
      marker: ``(3,)`` world position of the cap's marker after the last step.
      displacement: marker displacement since reset, in units of ``displacement_unit``.
    """

    data: mjx.Data
    marker: jax.Array
    displacement: jax.Array


class PamHand(Environment):
    """Shadow-hand thumb and first finger, six PAM-pair joints, unscrewing a bottle cap (MJX).

    Args:
      dtype: ``"float32"`` or ``"float64"`` (the latter needs x64 enabled while building and using).
      physics_steps_per_action: physics steps per action (50 x 5 ms = the paper's 0.25 s).
      constants: the model's :class:`~envs.hand_model.HandConstants` (defaults if None).
      init_pressure_noise: half-width, as a fraction of ``p_max``, of a uniform perturbation of the
        initial muscle pressures drawn from the reset key; 0 (default) gives the paper's fixed
        initial state.
      settle_time: seconds the initial posture is simulated (C MuJoCo, muscles at ``p_init``, valves
        shut) so that the fixed initial state is at rest under gravity.
    """

    #: scale (rad/s) dividing joint velocities in the observation.
    velocity_scale: float = 1.0
    observation_size: int = 24

    def __init__(
        self,
        dtype="float32",
        physics_steps_per_action: int = 50,
        constants: HandConstants | None = None,
        init_pressure_noise: float = 0.0,
        settle_time: float = 1.0,
    ):
        self.dtype = jnp.dtype(dtype)
        if self.dtype not in (jnp.dtype(jnp.float32), jnp.dtype(jnp.float64)):
            raise ValueError(f"dtype must be float32 or float64, got {self.dtype}")
        if self.dtype == jnp.float64 and not jax.config.jax_enable_x64:
            raise ValueError(
                "dtype float64 needs x64: build and use the env inside `with jax.enable_x64(True):`"
            )
        self.constants = c = constants or HandConstants()
        self.physics_steps_per_action = int(physics_steps_per_action)
        self.action_dt = self.physics_steps_per_action * c.timestep
        self.init_pressure_noise = float(init_pressure_noise)
        self.joint_names = JOINT_NAMES

        self.mj_model = m = build_model(c)
        names = [m.actuator(i).name for i in range(m.nu)]
        if tuple(names) != ACTUATOR_NAMES:
            raise AssertionError(f"unexpected actuator order {names}")
        self._qpos_idx = np.array([m.jnt_qposadr[m.joint(j).id] for j in JOINT_NAMES])
        self._qvel_idx = np.array([m.jnt_dofadr[m.joint(j).id] for j in JOINT_NAMES])
        self._cap_qpos = int(m.jnt_qposadr[m.joint("cap").id])
        self._cap_qvel = int(m.jnt_dofadr[m.joint("cap").id])
        self._marker_id = int(m.site("marker").id)
        self._cap_center = jnp.asarray(m.body("cap").pos[:2], self.dtype)
        #: marker's distance from the cap's axis (m) and the unit of its displacement (m).
        self.marker_radius = float(np.linalg.norm(m.site("marker").pos[:2]))
        self.displacement_unit = self.marker_radius * SUCCESS_ANGLE / (SUCCESS_RETURN / 1000.0)

        self._codes = codes = action_code_table()
        self.action_codes = jnp.asarray(codes, jnp.float32)
        self._ctrl_table = jnp.asarray(codes * c.fill_rate, self.dtype)

        # the fixed initial state: muscles co-contracted at p_init, settled at rest under gravity.
        d = mujoco.MjData(m)
        d.act[:] = c.p_init
        for _ in range(int(round(settle_time / c.timestep))):
            mujoco.mj_step(m, d)
        d.time = 0.0
        mujoco.mj_forward(m, d)
        self.mj_init_data = d  # kept for C MuJoCo reference rollouts (copy before stepping)

        mx = mjx.put_model(m)
        dx = mjx.put_data(m, d)
        self.mjx_model = self._cast(mx)
        dx = self._cast(dx)
        # match the integer dtypes mjx.step produces (e.g. contact geom ids are int64 under x64),
        # so that the initial data is a valid scan carry.
        out = jax.eval_shape(mjx.step, self.mjx_model, dx)

        def match_int(x, o):
            if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jnp.integer):
                return x.astype(o.dtype)
            return x

        self._init_data = jax.tree_util.tree_map(match_int, dx, out)
        self._init_marker = jnp.asarray(d.site_xpos[self._marker_id], self.dtype)

    # ------------------------------------------------------------------------------------------
    def _cast(self, tree):
        """Casts floating leaves to ``self.dtype`` (put_model/put_data follow the x64 flag)."""

        def cast(x):
            if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jnp.floating):
                return x.astype(self.dtype)
            return x

        return jax.tree_util.tree_map(cast, tree)

    def observe(self, data: mjx.Data) -> jax.Array:
        """The 24-D scaled observation of an ``mjx.Data`` (see the module docstring)."""
        p_max = self.constants.p_max
        q = data.qpos[self._qpos_idx]
        qd = data.qvel[self._qvel_idx] / self.velocity_scale
        p = data.act.reshape(6, 2) / p_max
        return jnp.concatenate([q[:, None], qd[:, None], p], axis=1).reshape(-1)

    def _metrics(self, data: mjx.Data, displacement: jax.Array) -> dict:
        return {
            "cap_angle": data.qpos[self._cap_qpos],
            "cap_velocity": data.qvel[self._cap_qvel],
            "displacement": displacement,
        }

    def _marker_position(self, data: mjx.Data) -> jax.Array:
        # mjx.step leaves site_xpos at the positions before its last integration; recompute them
        # for the final qpos.
        return mjx.kinematics(self.mjx_model, data).site_xpos[self._marker_id].astype(self.dtype)

    def _arc(self, before: jax.Array, after: jax.Array) -> jax.Array:
        """Signed arc length (m) the marker travelled from ``before`` to ``after`` about the cap's
        axis (valid for less than half a turn per step, i.e. always)."""
        a = before[:2] - self._cap_center
        b = after[:2] - self._cap_center
        angle = jnp.arctan2(a[0] * b[1] - a[1] * b[0], a[0] * b[0] + a[1] * b[1])
        return self.marker_radius * angle

    # ------------------------------------------------------------------------------------------
    def reset(self, key: jax.Array) -> State:
        data = self._init_data
        if self.init_pressure_noise > 0.0:
            c = self.constants
            noise = jax.random.uniform(
                key, data.act.shape, self.dtype, -self.init_pressure_noise, self.init_pressure_noise
            )
            data = data.replace(act=jnp.clip(data.act + noise * c.p_max, 0.0, c.p_max))
        zero = jnp.zeros((), self.dtype)
        ps = HandPipelineState(data=data, marker=self._init_marker, displacement=zero)
        return State(
            obs=self.observe(data),
            reward=zero,
            pipeline_state=ps,
            metrics=self._metrics(data, zero),
        )

    def step(self, state: State, action: jax.Array) -> State:
        ps: HandPipelineState = state.pipeline_state
        data = ps.data.replace(ctrl=self._ctrl_table[action])

        def physics_step(d, _):
            out = mjx.step(self.mjx_model, d)
            # a no-op unless a float32 env runs with x64 enabled, where some of MJX's internal
            # constants would promote fields to float64
            return jax.tree_util.tree_map(lambda o, i: o.astype(i.dtype), out, d), None

        data, _ = jax.lax.scan(physics_step, data, None, length=self.physics_steps_per_action)
        marker = self._marker_position(data)
        step_displacement = self._arc(ps.marker, marker) / self.displacement_unit
        displacement = ps.displacement + step_displacement
        reward = (1000.0 * step_displacement).astype(self.dtype)
        ps = HandPipelineState(data=data, marker=marker, displacement=displacement)
        return State(
            obs=self.observe(data),
            reward=reward,
            pipeline_state=ps,
            metrics=self._metrics(data, displacement),
        )

    def success(self, state: State) -> jax.Array:
        """True once the cap has turned (unscrewed) more than 120 degrees."""
        return state.metrics["cap_angle"] > SUCCESS_ANGLE

    # ------------------------------------------------------------------------------------------
    def ctrl(self, action: int) -> np.ndarray:
        """The actuator controls (pressure rates, bar/s) of an action, as set during its steps."""
        return self._codes[int(action)].astype(np.float64) * self.constants.fill_rate

    def mujoco_rollout(self, actions) -> dict:
        """Reference rollout in C MuJoCo (``mj_step``) from the same initial state; returns numpy
        arrays ``qpos (T+1, nq)``, ``qvel (T+1, nv)``, ``act (T+1, na)`` after each action."""
        m = self.mj_model
        d = mujoco.MjData(m)
        for name in ("qpos", "qvel", "act", "qacc_warmstart", "ctrl"):
            getattr(d, name)[:] = getattr(self.mj_init_data, name)
        d.time = self.mj_init_data.time
        out = {"qpos": [d.qpos.copy()], "qvel": [d.qvel.copy()], "act": [d.act.copy()]}
        for a in actions:
            d.ctrl[:] = self.ctrl(a)
            for _ in range(self.physics_steps_per_action):
                mujoco.mj_step(m, d)
            out["qpos"].append(d.qpos.copy())
            out["qvel"].append(d.qvel.copy())
            out["act"].append(d.act.copy())
        return {k: np.array(v) for k, v in out.items()}
