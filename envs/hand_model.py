"""MuJoCo model of two PAM-driven Shadow-hand fingers and a bottle cap (Cui et al. 2016, Sec. V).

Everything physical lives in :class:`HandConstants`; :func:`build_mjcf` turns it into an MJCF
string and :func:`build_model` compiles that into a :class:`mujoco.MjModel` (for C MuJoCo and MJX).

Layout (world frame, metres; z up, the cap's axis is the world z axis, its centre the origin)
-------------------------------------------------------------------------------------------
* The **cap** is a body on a hinge about z with viscous damping and a friction loss (the torque a
  cracked-open, right-hand-threaded cap needs to keep turning).  It is drawn as a cylinder, but its
  collision shape is a sphere of the cap's radius whose equator is the knurled rim: the pads touch
  it within a few millimetres of the equator (the contact height stays inside the rim's
  +-``cap_half_height``), where a sphere and a cylinder have the same horizontal normal.  A cylinder
  geom would go through MJX's signed-distance collision path (slower, and in float32 it drifted far
  from C MuJoCo); a capsule would do, but MJX's capsule routines regularise the closest-point
  projection with an absolute 1e-6 m^2, which at this millimetre scale moves the contact by ~10 um
  and tilts its normal by ~2e-3 rad relative to C MuJoCo.  Sphere-sphere contact is computed
  identically by both.  A red ``marker`` site sits on the top edge of the rim at +x.  Positive hinge
  angle is counter-clockwise seen from above, which unscrews a right-hand thread.
* The **first finger** hangs from above on the +x side, the **thumb** on the -x side (the same chain
  turned 180 degrees about z, with the thumb's link lengths), so that the end of each distal link,
  the pad (a sphere of the distal radius, the contact geom), is at the cap's mid-height and
  ``pad_gap`` off the rim ("the initial position was fixed to be close to bottle cap").  The fingers
  may be tilted from the vertical by ``finger_tilt`` (default 0).
* Three hinge joints per finger (axes in the finger's own frame; fingers point along local -z):

  ``*_abd``   (Shadow J4, at the knuckle, axis = local y = the rim's tangent):  swings the finger in
              the radial plane; positive presses the pad onto the rim (the grip joint).
  ``*_mcp``   (Shadow J3, at the knuckle, axis = local x):  flexion in the plane tangent to the rim;
              positive sweeps the pad counter-clockwise along the rim (the unscrewing stroke).
  ``*_pip``   (Shadow J2; the thumb's is called ``th_ip``):  same plane and sign as the MCP, on the
              middle link.  The distal link is rigid on the middle link (Shadow's J1 is
              tendon-coupled to J2; it is not a separately controlled joint).

  So a cap turn is "grip (abd +), twist (mcp/pip +), release (abd -), return (mcp/pip -)": while the
  pad is pressed on the rim the tangential sweep drags the rim along by friction; when released, the
  cap's friction loss holds it where it is, and the finger sweeps back without touching it.
* Contacts exist only between the two pads and the cap, as explicit ``<pair>``s; every other geom
  has contype = conaffinity = 0.  (Over random valve sequences the middle links stay more than
  9 mm from the cap and the distal links touch it only at the pad.)

Pneumatic artificial muscles
----------------------------
Each joint has an antagonistic pair (``<joint>_flex`` pulls the joint positive, ``<joint>_ext``
negative).  A muscle is a ``general`` actuator:

* ``dyntype="integrator"``: the activation is the chamber pressure P (bar), d P / dt = ctrl, with
  ctrl = u * ``fill_rate`` for the valve command u in {-1 release, 0 keep, 1 fill}, clamped to
  ``actrange`` [0, ``p_max``].
* ``gaintype="affine"``: a linearised McKibben muscle whose pull falls linearly with contraction,
  F = P * ``force_per_bar`` * (1 - s * theta / span), s = +1 for the flexor and -1 for the extensor,
  so it vanishes when the muscle has contracted to the joint angle ``span`` (per joint).  In MuJoCo
  terms (actuator length l = gear * theta, gear = -r for the flexor, +r for the extensor):
  force = P * (-g0 - g1 * l) with g0 = force_per_bar, g1 = g0 / (r * span).
* ``forcerange`` [-force_max, 0]: a muscle can only pull.

For the pair the joint torque is r * (F1 - F2) (+ gravity, contact, damping), its equilibrium is
theta* = span * (P1 - P2) / (P1 + P2) and its stiffness r * g0 * (P1 + P2) / span: the pressure
difference sets the posture, the co-contraction the stiffness, as in a real antagonistic PAM joint.
"""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np

#: Joint names in the order used by observations and valve commands: first finger (ff), thumb (th).
JOINT_NAMES: tuple[str, ...] = ("ff_abd", "ff_mcp", "ff_pip", "th_abd", "th_mcp", "th_ip")
#: Actuator names: for every joint the flexor (valve u1, pressure P1) then the extensor (u2, P2).
ACTUATOR_NAMES: tuple[str, ...] = tuple(f"{j}_{m}" for j in JOINT_NAMES for m in ("flex", "ext"))


@dataclasses.dataclass(frozen=True)
class HandConstants:
    """Physical constants of the simulated hand and cap (SI units unless stated; pressures in bar).

    The values follow the Shadow Dexterous Hand's finger dimensions; the muscle, valve and cap
    figures are plausible magnitudes for a small air-muscle hand chosen so that the task is both
    physical (fingertip forces of a few newtons) and solvable by the paper's discrete actions.
    """

    # --- integration -------------------------------------------------------------------------
    #: physics time step (s); 50 of them make the paper's 0.25 s action.
    timestep: float = 0.005
    #: Newton solver iterations: it converges in a few on this small problem (with one iteration
    #: C MuJoCo goes unstable under random valve commands).
    solver_iterations: int = 4
    #: line-search iterations.  With fewer the friction-loss constraint of the light cap is not
    #: resolved: under random valve commands with 4 the cap was still spinning at ~2 rad/s 0.2 s
    #: after the pads had let go; with 12 it stops (< 1e-9 rad/s).
    ls_iterations: int = 12
    #: solver tolerance (MuJoCo's default).  With 0 MJX and C MuJoCo always run the same number of
    #: Newton iterations and agree to rounding in float64 (the default lets them stop at different
    #: iterations: ~1e-6 differences).
    solver_tolerance: float = 1e-8

    # --- finger geometry (Shadow hand link lengths and radii) ---------------------------------
    #: first finger proximal, middle, distal link lengths (m).
    ff_lengths: tuple[float, float, float] = (0.045, 0.025, 0.026)
    #: thumb proximal, middle, distal link lengths (m).
    th_lengths: tuple[float, float, float] = (0.038, 0.032, 0.0275)
    #: first finger capsule radii (m): a Shadow finger is about 20 mm wide.
    ff_radii: tuple[float, float, float] = (0.010, 0.009, 0.008)
    #: thumb capsule radii (m), a little thicker than the finger.
    th_radii: tuple[float, float, float] = (0.011, 0.010, 0.009)
    #: link masses (kg), proximal to distal.
    ff_masses: tuple[float, float, float] = (0.020, 0.012, 0.010)
    th_masses: tuple[float, float, float] = (0.025, 0.015, 0.012)
    #: tilt of each (straight) finger from the vertical towards the cap (rad).  Vertical fingers
    #: make the grip stroke horizontal at the pad, so that the pads stay at the rim's height
    #: (contacts within 7.5 mm above the rim's mid-height under random commands); tilted by 25
    #: degrees the grip also lifts the pads and a sixth of the contacts were above the rim.
    finger_tilt: float = 0.0
    #: initial clearance between each pad and the rim (m).
    pad_gap: float = 0.003

    # --- joints --------------------------------------------------------------------------------
    #: tendon moment arm of every muscle (m).
    moment_arm: float = 0.008
    #: joint angle (rad) at which a single fully contracted muscle stops pulling: the posture range
    #: of the grip joint (abd) and of the two flexion joints (mcp, pip / ip).  The grip joint needs
    #: a large span so that a filled flexor still presses the pad with a few newtons after contact
    #: (about 0.03 rad); the flexion span sets the stroke along the rim (pad travel about
    #: 2 * 0.12 rad * 0.1 m = 24 mm for a full MCP stroke).
    abd_span: float = 0.30
    flex_span: float = 0.12
    #: joint limits (rad), a little beyond the spans so that they are seldom reached.
    abd_range: float = 0.40
    flex_range: float = 0.20
    #: solver reference (time constant s, damping ratio) of the joint limits: the stiffest MuJoCo
    #: allows at a 5 ms step (its default, 0.02 s, let a pad pushed past the cap carry the grip
    #: joint 0.085 rad beyond its limit).
    limit_solref: tuple[float, float] = (0.01, 1.0)
    #: reflected inertia of pulley, tendon and muscle at each joint (kg m^2).  About the finger's
    #: own inertia about the knuckle; it also keeps the stiffest joint (the PIP) far inside the
    #: stability limit of the explicit 5 ms treatment of the muscles' position stiffness.
    joint_armature: float = 1.0e-4
    #: viscous joint damping (N m s / rad): 0.6 to 1 of critical at the muscles' stiffness at the
    #: initial co-contraction.
    joint_damping: float = 0.03

    # --- pneumatic artificial muscles ----------------------------------------------------------
    #: maximum (supply) gauge pressure (bar): typical for small McKibben muscles.
    p_max: float = 4.0
    #: valve fill / release rate (bar / s): a quarter of p_max per 0.25 s action, so an empty
    #: muscle is full after four "fill" actions and a co-contracted joint (P1 = P2 = p_max / 2)
    #: moves from the middle of its span to an end in two (1, -1) actions.  (With twice the rate
    #: one grip-twist pair turns the cap by 50 degrees in half a second, a violent motion.)
    fill_rate: float = 4.0
    #: pull of a muscle per bar at zero contraction (N / bar): 40 N at 4 bar.
    force_per_bar: float = 10.0
    #: muscle force limit (N), also the magnitude of ``forcerange``.
    force_max: float = 60.0
    #: initial pressure of every muscle (bar): co-contracted, posture at the middle of each span.
    p_init: float = 2.0

    # --- cap -----------------------------------------------------------------------------------
    #: cap radius (m): a 30 mm bottle cap; the marker sits on its rim.
    cap_radius: float = 0.015
    #: half-height of the cap's cylindrical rim (m), visual only (the collision sphere's equator
    #: is the rim).
    cap_half_height: float = 0.008
    #: cap mass (kg).
    cap_mass: float = 0.005
    #: added rotational inertia of the cap's hinge (kg m^2): stands for the thread's and the
    #: bottle's share of the motion, and bounds the otherwise tiny inertia of the cap itself
    #: (4.5e-7 kg m^2), which would make the friction-loss constraint stiff.
    cap_armature: float = 2.0e-5
    #: viscous damping of the thread (N m s / rad).
    cap_damping: float = 2.0e-4
    #: friction loss of the thread (N m): a loosened cap still needs about 1 N at its rim to keep
    #: turning; it also holds the cap still when the fingers let go (no spinning back).
    cap_frictionloss: float = 0.015
    #: Coulomb friction coefficient between a finger pad and the (knurled) rim.
    pad_friction: float = 1.0
    #: contact solver reference (time constant s, damping ratio) of the pad-rim contacts.
    contact_solref: tuple[float, float] = (0.01, 1.0)
    #: contact impedance (dmin, dmax, width m) of the pad-rim contacts.
    contact_solimp: tuple[float, float, float] = (0.95, 0.99, 0.001)

    # --- derived quantities --------------------------------------------------------------------
    def span(self, joint: str) -> float:
        """The posture span (rad) of a joint by name."""
        return self.abd_span if joint.endswith("_abd") else self.flex_span

    def joint_range(self, joint: str) -> float:
        """Half-width (rad) of a joint's symmetric range."""
        return self.abd_range if joint.endswith("_abd") else self.flex_range

    def finger_base(self, lengths: tuple[float, float, float], pad_radius: float):
        """Knuckle position (x, z) of a finger on the +x side so that its pad centre is at
        radius cap_radius + pad_radius + pad_gap and height 0 when all its joints are at 0."""
        total = float(sum(lengths))
        x = self.cap_radius + pad_radius + self.pad_gap + total * math.sin(self.finger_tilt)
        z = total * math.cos(self.finger_tilt)
        return x, z


def _fmt(*values: float) -> str:
    return " ".join(f"{v:.9g}" for v in values)


def _finger_xml(c: HandConstants, prefix: str, side: float) -> str:
    """One finger's body tree. ``side`` is +1 for the +x side (first finger), -1 for the thumb."""
    lengths = c.ff_lengths if prefix == "ff" else c.th_lengths
    radii = c.ff_radii if prefix == "ff" else c.th_radii
    masses = c.ff_masses if prefix == "ff" else c.th_masses
    j3 = "pip" if prefix == "ff" else "ip"
    bx, bz = c.finger_base(lengths, radii[2])
    # orientation: rotate about z by 0 or pi (which side), then about the local y by the tilt.
    yaw = 0.0 if side > 0 else math.pi
    qz = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
    qy = np.array([math.cos(c.finger_tilt / 2), 0.0, math.sin(c.finger_tilt / 2), 0.0])
    quat = np.empty(4)
    mujoco.mju_mulQuat(quat, qz, qy)
    lp, lm, ld = lengths
    rp, rm, rd = radii
    mp, mm, md = masses

    def joint(name: str, axis: str) -> str:
        rng = c.joint_range(name)
        return f'<joint name="{name}" axis="{axis}" range="{_fmt(-rng, rng)}"/>'

    return f"""
    <body name="{prefix}_proximal" pos="{_fmt(side * bx, 0.0, bz)}" quat="{_fmt(*quat)}">
      {joint(f"{prefix}_abd", "0 1 0")}
      {joint(f"{prefix}_mcp", "1 0 0")}
      <geom name="{prefix}_proximal" fromto="{_fmt(0, 0, 0, 0, 0, -lp)}" size="{rp:.9g}"
            mass="{mp:.9g}"/>
      <body name="{prefix}_middle" pos="{_fmt(0, 0, -lp)}">
        {joint(f"{prefix}_{j3}", "1 0 0")}
        <geom name="{prefix}_middle" fromto="{_fmt(0, 0, 0, 0, 0, -lm)}" size="{rm:.9g}"
              mass="{mm:.9g}"/>
        <body name="{prefix}_distal" pos="{_fmt(0, 0, -lm)}">
          <geom name="{prefix}_distal" fromto="{_fmt(0, 0, 0, 0, 0, -ld)}" size="{rd:.9g}"
                mass="{md:.9g}" rgba="0.85 0.7 0.6 1"/>
          <geom name="{prefix}_pad" type="sphere" pos="{_fmt(0, 0, -ld)}" size="{rd:.9g}" mass="0"
                rgba="0.85 0.7 0.6 1"/>
          <site name="{prefix}_pad" pos="{_fmt(0, 0, -ld)}" size="0.002"/>
        </body>
      </body>
    </body>"""


def _muscles_xml(c: HandConstants) -> str:
    lines = []
    for j in JOINT_NAMES:
        g0 = c.force_per_bar
        g1 = g0 / (c.moment_arm * c.span(j))
        for muscle, gear in (("flex", -c.moment_arm), ("ext", c.moment_arm)):
            lines.append(
                f'<general name="{j}_{muscle}" joint="{j}" gear="{gear:.9g}" dyntype="integrator"'
                f' gaintype="affine" gainprm="{_fmt(-g0, -g1, 0.0)}" biastype="none"'
                f' ctrlrange="{_fmt(-c.fill_rate, c.fill_rate)}" actrange="{_fmt(0.0, c.p_max)}"'
                f' forcerange="{_fmt(-c.force_max, 0.0)}"/>'
            )
    return "\n    ".join(lines)


def _pairs_xml(c: HandConstants) -> str:
    friction = _fmt(c.pad_friction, c.pad_friction, 0.005, 0.0001, 0.0001)
    lines = []
    for prefix in ("ff", "th"):
        lines.append(
            f'<pair geom1="{prefix}_pad" geom2="cap_collision" condim="3" friction="{friction}"'
            f' solref="{_fmt(*c.contact_solref)}" solimp="{_fmt(*c.contact_solimp)}"/>'
        )
    return "\n    ".join(lines)


def build_mjcf(c: HandConstants | None = None) -> str:
    """The MJCF text of the hand-and-cap model for constants ``c`` (defaults if None)."""
    c = c or HandConstants()
    r, h = c.cap_radius, c.cap_half_height
    return f"""<mujoco model="pam_shadow_hand_bottle_cap">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{c.timestep:.9g}" integrator="implicitfast" solver="Newton" cone="pyramidal"
          iterations="{c.solver_iterations}" ls_iterations="{c.ls_iterations}"
          tolerance="{c.solver_tolerance:.9g}"/>
  <default>
    <geom type="capsule" contype="0" conaffinity="0" rgba="0.75 0.75 0.8 1"/>
    <joint type="hinge" armature="{c.joint_armature:.9g}" damping="{c.joint_damping:.9g}"
           solreflimit="{_fmt(*c.limit_solref)}"/>
    <general ctrllimited="true" actlimited="true" forcelimited="true"/>
  </default>
  <worldbody>
    <light pos="0 -0.3 0.4" dir="0 0.6 -0.8"/>
    <geom name="bottle" type="cylinder" size="{_fmt(r * 1.05, 0.04)}" pos="{_fmt(0, 0, -h - 0.04)}"
          rgba="0.6 0.8 0.9 0.6"/>
    <body name="cap">
      <joint name="cap" axis="0 0 1" armature="{c.cap_armature:.9g}"
             damping="{c.cap_damping:.9g}" frictionloss="{c.cap_frictionloss:.9g}"/>
      <geom name="cap_collision" type="sphere" size="{r:.9g}" mass="{c.cap_mass:.9g}" group="3"/>
      <geom name="cap_visual" type="cylinder" size="{_fmt(r, h)}" mass="0" rgba="0.2 0.4 0.9 1"/>
      <site name="marker" pos="{_fmt(r, 0, h)}" size="0.002" rgba="1 0 0 1"/>
    </body>{_finger_xml(c, "ff", +1.0)}{_finger_xml(c, "th", -1.0)}
  </worldbody>
  <contact>
    {_pairs_xml(c)}
  </contact>
  <actuator>
    {_muscles_xml(c)}
  </actuator>
</mujoco>
"""


def build_model(c: HandConstants | None = None) -> mujoco.MjModel:
    """Compiles :func:`build_mjcf` into a :class:`mujoco.MjModel`."""
    return mujoco.MjModel.from_xml_string(build_mjcf(c))
