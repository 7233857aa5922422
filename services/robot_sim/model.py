"""The KUKA LBR iiwa 14 R820 with a spring-loaded marker above an acrylic plate, as MJCF.

Written by the project from the public datasheet figures (DESIGN.md): link
offsets 0.36 / 0.42 / 0.40 / 0.126 m (base→A2, A2→A4, A4→A6, A6→flange), the
joint ranges, maximum speeds and torques. Masses (about 22 kg moving, 30 kg
with the base) and inertias are plausible, not KUKA's: inertias follow from
capsule geoms of the given masses. Axes: A1 z, A2 y, A3 z, A4 -y, A5 z, A6 y,
A7 z; at q = 0 the arm points straight up.

The tool: a holder fixed to the flange carries the marker on a slide joint
along the tool axis with a spring (the paper's 3-D-printed holder with a
spring). ``tcp`` is the marker's nominal tip with the spring at rest — the
point trajectories are written for; ``pen_tip`` is where the marker really
is. Pressing the TCP below the plate surface compresses the spring, which
sets the drawing force.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lap_common.robot.iiwa14 import (
    AXES,
    FLANGE_OFFSET,
    HOLDER_LENGTH_M,
    JOINT_OFFSETS,
    JOINT_RANGE,
    JOINT_SPEED,
    JOINT_TORQUE,
)

#: Where the robot's figures come from (one place: the robot layer).
__all__ = [
    "AXES", "FLANGE_OFFSET", "JOINT_OFFSETS", "JOINT_RANGE", "JOINT_SPEED", "JOINT_TORQUE",
    "ModelSpec", "PenSpec", "PlateSpec", "mjcf",
]  # fmt: skip
#: Link masses, kg (the base, 5 kg, is fixed).
LINK_MASS = np.array([4.0, 4.0, 3.0, 2.7, 1.7, 1.8, 0.3])
LINK_RADIUS = np.array([0.07, 0.07, 0.06, 0.06, 0.05, 0.05, 0.04])
#: Reflected rotor inertia at each joint, kg·m² (keeps 1 kHz control stable).
ARMATURE = np.array([0.4, 0.4, 0.2, 0.2, 0.1, 0.05, 0.05])
#: Joint viscous friction, N·m·s/rad.
DAMPING = np.array([0.5, 0.5, 0.3, 0.3, 0.2, 0.1, 0.1])


@dataclass(frozen=True)
class PenSpec:
    """The spring-loaded marker.

    holder_length_m : flange → TCP (nominal marker tip), m
    stiffness_n_m : spring, N/m; travel_m : how far the marker can retract, m
    damping_n_s_m : of the slide, N·s/m; mass_kg : of the marker
    """

    holder_length_m: float = HOLDER_LENGTH_M
    stiffness_n_m: float = 800.0
    travel_m: float = 0.012
    damping_n_s_m: float = 15.0
    mass_kg: float = 0.1


@dataclass(frozen=True)
class PlateSpec:
    """The acrylic plate: a box whose top surface is at ``surface_m``.

    centre_m : (x, y) of its centre, m; surface_m : height of the top at the
    centre, m; tilt_rad : rotation about x then y through the centre of the top,
    rad (0, 0: horizontal); size_m : (x, y) edge lengths, m; thickness_m,
    friction (sliding).
    """

    centre_m: tuple[float, float] = (0.55, 0.0)
    surface_m: float = 0.102
    tilt_rad: tuple[float, float] = (0.0, 0.0)
    size_m: tuple[float, float] = (0.5, 0.6)
    thickness_m: float = 0.008
    friction: float = 0.15

    def __post_init__(self) -> None:
        if max(abs(a) for a in self.tilt_rad) > 0.5:
            raise ValueError(f"plate tilt must be within ±0.5 rad, got {self.tilt_rad}")
        if not (self.thickness_m > 0 and min(self.size_m) > 0):
            raise ValueError("plate size and thickness must be > 0")


@dataclass(frozen=True)
class ModelSpec:
    pen: PenSpec = field(default_factory=PenSpec)
    plate: PlateSpec = field(default_factory=PlateSpec)
    timestep_s: float = 0.001


def _f(v: float | np.floating) -> str:
    return f"{float(v):.12g}"


def mjcf(spec: ModelSpec | None = None) -> str:
    """The MJCF document of the robot, the marker and the plate."""
    spec = spec or ModelSpec()
    pen, plate = spec.pen, spec.plate
    bodies = []
    indent = "    "
    for i in range(7):
        length = JOINT_OFFSETS[i + 1] if i < 6 else FLANGE_OFFSET
        axis = " ".join(_f(a) for a in AXES[i])
        bodies.append(
            f'{indent * (i + 2)}<body name="link{i + 1}" pos="0 0 {_f(JOINT_OFFSETS[i])}">\n'
            f'{indent * (i + 3)}<joint name="a{i + 1}" axis="{axis}" '
            f'range="{_f(-JOINT_RANGE[i])} {_f(JOINT_RANGE[i])}" armature="{_f(ARMATURE[i])}" '
            f'damping="{_f(DAMPING[i])}"/>\n'
            f'{indent * (i + 3)}<geom class="link" fromto="0 0 0 0 0 {_f(length)}" '
            f'size="{_f(LINK_RADIUS[i])}" mass="{_f(LINK_MASS[i])}"/>'
        )
    tool = f"""
{indent * 9}<site name="flange" pos="0 0 {_f(FLANGE_OFFSET)}"/>
{indent * 9}<body name="tool" pos="0 0 {_f(FLANGE_OFFSET)}">
{indent * 10}<geom class="link" type="cylinder"
{indent * 10}  fromto="0 0 0 0 0 {_f(pen.holder_length_m - 0.03)}" size="0.025" mass="0.3"/>
{indent * 10}<site name="tcp" pos="0 0 {_f(pen.holder_length_m)}"/>
{indent * 10}<body name="pen" pos="0 0 {_f(pen.holder_length_m)}">
{indent * 11}<joint name="pen" type="slide" axis="0 0 1" range="{_f(-pen.travel_m)} 0.002"
{indent * 11}  stiffness="{_f(pen.stiffness_n_m)}" springref="0"
{indent * 11}  damping="{_f(pen.damping_n_s_m)}" limited="true"/>
{indent * 11}<geom name="pen_body" class="link" fromto="0 0 -0.06 0 0 -0.012" size="0.006"
{indent * 11}  contype="0" mass="{_f(pen.mass_kg)}"/>
{indent * 11}<geom name="pen_tip" type="sphere" size="0.003" pos="0 0 -0.003" mass="0.001"
{indent * 11}  contype="1" conaffinity="1" condim="3"
{indent * 11}  friction="{_f(plate.friction)} 0.005 0.0001" solref="-5000 -100"/>
{indent * 11}<site name="pen_tip" pos="0 0 0"/>
{indent * 10}</body>
{indent * 9}</body>"""
    closing = "\n".join(f"{indent * (i + 2)}</body>" for i in reversed(range(7)))
    actuators = "\n".join(
        f'    <motor name="a{i + 1}" joint="a{i + 1}" ctrllimited="true" '
        f'ctrlrange="{_f(-JOINT_TORQUE[i])} {_f(JOINT_TORQUE[i])}"/>'
        for i in range(7)
    )
    px, py = plate.centre_m
    sx, sy = plate.size_m
    return f"""<mujoco model="lap_iiwa14">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{_f(spec.timestep_s)}" integrator="implicitfast" cone="elliptic"
      gravity="0 0 -9.81"/>
  <default>
    <default class="link">
      <geom type="capsule" contype="2" conaffinity="0" rgba="1 0.5 0.1 1"/>
    </default>
  </default>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="2 2 0.1" pos="0 0 -0.001" contype="1" conaffinity="3"
        rgba="0.3 0.3 0.3 1"/>
    <geom name="base" type="cylinder" fromto="0 0 0 0 0 0.1575" size="0.09" contype="0"
        conaffinity="0" rgba="0.3 0.3 0.3 1"/>
    <body name="plate" pos="{_f(px)} {_f(py)} {_f(plate.surface_m)}"
        euler="{_f(plate.tilt_rad[0])} {_f(plate.tilt_rad[1])} 0">
      <geom name="plate" type="box" size="{_f(sx / 2)} {_f(sy / 2)} {_f(plate.thickness_m / 2)}"
          pos="0 0 {_f(-plate.thickness_m / 2)}"
          contype="1" conaffinity="3" friction="{_f(plate.friction)} 0.005 0.0001"
          rgba="0.8 0.9 1 0.5"/>
    </body>
    <body name="robot">
{chr(10).join(bodies)}{tool}
{closing}
    </body>
  </worldbody>
  <actuator>
{actuators}
  </actuator>
</mujoco>
"""
