"""The bare resolved-rate step every robot benchmark measures itself against.

``make_bare_step(robot, damping)`` returns the least a resolved-rate servo has to do per control
tick, with nothing else: Pinocchio forward kinematics, updateFramePlacement, log6 of the pose
error, computeFrameJacobian (LOCAL) and a 6x6 damped least-squares solve through LAPACK's dposv
(the routine the servo uses). No limits, no scaling, no condition number, no validation.

Benchmarks are run as scripts (``.venv/bin/python benchmarks/<name>.py``), so their directory is
on ``sys.path``: import it as ``from baseline import make_bare_step``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import numpy.typing as npt
import pinocchio as pin
from scipy.linalg import lapack

from robot.model import RobotModel

Vector = npt.NDArray[np.float64]


def make_bare_step(
    robot: RobotModel, damping: float, gain: float = 0.5
) -> Callable[[Vector, pin.SE3], Vector]:
    """Return the bare step ``step(q, T_base_desired) -> dq``.

    Args:
        robot: the arm (the step uses a Pinocchio data of its own).
        damping: lambda of the damped least squares (m/rad, 1).
        gain: k, 1/s; the twist is ``k * log6(T_base_ee^-1 T_base_desired)``, LOCAL frame.

    Returns:
        A function of the joint positions (rad) and the desired effector pose (base frame)
        returning the joint velocities (rad/s), unconstrained.
    """
    model, fid = robot.model, robot.ee_frame_id
    data = robot.new_data()
    lam2_eye = np.eye(6) * damping**2

    def bare_step(q: Vector, T_base_desired: pin.SE3) -> Vector:
        pin.forwardKinematics(model, data, q)
        T = pin.updateFramePlacement(model, data, fid)
        twist = gain * pin.log6(T.actInv(T_base_desired)).vector
        J = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL)
        _, y, _ = lapack.dposv(J.dot(J.T) + lam2_eye, twist)
        dq: Vector = J.T.dot(y)
        return dq

    return bare_step
