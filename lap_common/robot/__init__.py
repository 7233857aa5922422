"""The robot layer: the KUKA LBR iiwa 14 R820's kinematics, limits and trajectory checks,
without a simulator. What robot-sim, the executor, the learning service and a real-robot
driver share. Imports only ``lap_common.core`` (and numpy)."""
