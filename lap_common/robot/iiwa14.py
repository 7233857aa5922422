"""The KUKA LBR iiwa 14 R820: its kinematic chain, limits and the margins LAP keeps.

Written from the public datasheet figures (DESIGN.md): link offsets 0.36 / 0.42 /
0.40 / 0.126 m (base→A2, A2→A4, A4→A6, A6→flange), joint ranges, maximum speeds and
torques. Axes: A1 z, A2 y, A3 z, A4 -y, A5 z, A6 y, A7 z; at q = 0 the arm points
straight up. The one place these numbers live: robot-sim builds its MJCF from them,
the executor plans within them, the learning service checks robot states against
them, and a driver for a real iiwa serves the same limits.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

DEG = np.pi / 180.0

#: Joint ranges, rad (datasheet: ±170, ±120, ±170, ±120, ±170, ±120, ±175 °).
JOINT_RANGE: FloatArray = np.array([170, 120, 170, 120, 170, 120, 175], dtype=float) * DEG
#: Maximum joint speeds, rad/s (datasheet: 85, 85, 100, 75, 130, 135, 135 °/s).
JOINT_SPEED: FloatArray = np.array([85, 85, 100, 75, 130, 135, 135], dtype=float) * DEG
#: Maximum joint torques, N·m (datasheet).
JOINT_TORQUE: FloatArray = np.array([320, 320, 176, 176, 110, 40, 40], dtype=float)
#: Joint acceleration limits, rad/s². Not in the datasheet: the project's choice, of the
#: order of what the KUKA controller allows a 14 kg arm on the base axes, more on the wrist.
JOINT_ACCEL: FloatArray = np.array([4.0, 4.0, 5.0, 5.0, 8.0, 8.0, 8.0])

#: Fraction of :data:`JOINT_SPEED` a commanded motion may use (the robot refuses faster
#: trajectories; its controller clamps to it).
VELOCITY_MARGIN = 0.9
#: A trajectory whose joints come this close to a range end is refused, rad.
RANGE_CHECK_MARGIN_RAD = 0.02
#: The controller keeps the commanded joints this far inside the ranges, rad.
RANGE_CONTROL_MARGIN_RAD = 0.05
#: A reported joint this far beyond its range is implausible (forged or corrupt), rad.
RANGE_PLAUSIBLE_SLACK_RAD = 0.1
#: A reported tool position farther than this from the base is implausible, m.
ENVELOPE_M = 1.5
#: The longest motion the robot executes in one request (after speed scaling), s: a work
#: cycle (5 minutes). A longer one is refused before any motion; split it into cycles.
MAX_EXECUTION_S = 300.0

#: Joint axes in their link frames.
AXES: FloatArray = np.array(
    [[0, 0, 1], [0, 1, 0], [0, 0, 1], [0, -1, 0], [0, 0, 1], [0, 1, 0], [0, 0, 1]], dtype=float
)
#: Height of each joint above the previous one along the straight arm, m. A2 is 0.36
#: above the base, A4 0.42 above A2, A6 0.40 above A4, the flange 0.126 above A6
#: (datasheet); A1, A3, A5, A7 sit between (their place does not change the
#: kinematics, their axes being collinear with the links).
JOINT_OFFSETS: FloatArray = np.array([0.1575, 0.2025, 0.2045, 0.2155, 0.1845, 0.2155, 0.081])
#: A7 → flange, m (0.081 + 0.045 = 0.126).
FLANGE_OFFSET = 0.045
#: A2 (the shoulder) in the base frame, m.
SHOULDER: FloatArray = np.array([0.0, 0.0, 0.36])
#: A2→A6 at full stretch, m (datasheet 0.42 + 0.40).
REACH = 0.82
#: The workspace LAP uses: the wrist point (A6) at most REACH - REACH_MARGIN_M from the
#: shoulder (short of the stretched arm's singularity), m ...
REACH_MARGIN_M = 0.02
#: ... and at least this far from it (closer, the arm folds onto its own base column), m.
MIN_REACH_M = 0.2
#: A6 → flange, m: the wrist point is this far behind the flange along the tool axis.
WRIST_TO_FLANGE_M = 0.126

#: The posture the redundant joint is pulled toward (the elbow up, the tool over the
#: plate pointing down), rad.
HOME_POSTURE: FloatArray = np.array([0.0, 0.6, 0.0, -1.3, 0.0, 1.25, 0.0])
#: The tool pointing down (TCP frame axes as columns): the arm's own orientation when it
#: reaches forward with A1 = A3 = A5 = A7 = 0.
TOOL_DOWN: FloatArray = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])
#: Flange → the marker's nominal tip (TCP) of the project's pen holder, m.
HOLDER_LENGTH_M = 0.12


def implausible_state(q: FloatArray, ee_position: FloatArray) -> str | None:
    """Why a reported robot state cannot be the iiwa's, or None.

    ``q`` (7,) rad, ``ee_position`` (3,) m. A joint beyond its range by more than
    :data:`RANGE_PLAUSIBLE_SLACK_RAD`, or a tool farther than :data:`ENVELOPE_M` from
    the base, is a forged or corrupt state (it would seed the IK wrongly).
    """
    q = np.asarray(q, dtype=float)
    over = np.abs(q) > JOINT_RANGE + RANGE_PLAUSIBLE_SLACK_RAD
    if over.any():
        j = int(np.argmax(over))
        return f"joint A{j + 1} at {q[j]:.3g} rad is beyond its range (±{JOINT_RANGE[j]:.2f} rad)"
    ee = np.asarray(ee_position, dtype=float)
    if float(np.linalg.norm(ee)) > ENVELOPE_M:
        return f"the tool at {tuple(float(v) for v in ee)} m is outside the robot's workspace"
    return None
