"""Forward kinematics of the iiwa of ``arl/Disentangle-v0`` (gripper and S included), from its URDF.

A pybullet DIRECT client of its own holding only the robot (no world, no collisions): the safety
layer's and the hardware env's model of the arm. ``fk(q)`` gives the world positions of the flange
(the gripper link's frame) and of the S's centre, the points the workspace box bounds and the reward's
distance is measured from.
"""

from __future__ import annotations

import contextlib
import tempfile
import threading
from pathlib import Path

import numpy as np
import pybullet as p

from common.envs.disentangle import LINK_GRIPPER, LINK_S, N_JOINTS, O_CENTRE, robot_urdf_text


class ArmKinematics:
    """The arm's joint limits (from the URDF) and its forward kinematics. Thread-safe; :meth:`close` it."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._client = p.connect(p.DIRECT)
        try:
            with tempfile.TemporaryDirectory(prefix="arl-kinematics-") as tmp:
                urdf = Path(tmp) / "robot.urdf"
                urdf.write_text(robot_urdf_text())
                self._robot = p.loadURDF(str(urdf), (0, 0, 0), useFixedBase=True, physicsClientId=self._client)
            infos = [p.getJointInfo(self._robot, j, physicsClientId=self._client) for j in range(N_JOINTS)]
        except BaseException:
            self.close()
            raise
        self.lower = np.array([i[8] for i in infos], dtype=np.float64)
        self.upper = np.array([i[9] for i in infos], dtype=np.float64)
        self.o_centre = np.array(O_CENTRE)

    @property
    def n_joints(self) -> int:
        return N_JOINTS

    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(flange, s_centre)``: world positions (m) at joint positions ``q``."""
        with self._lock:
            p.resetJointStatesMultiDof(self._robot, list(range(N_JOINTS)), [[float(v)] for v in q],
                                       physicsClientId=self._client)
            states = p.getLinkStates(self._robot, [LINK_GRIPPER, LINK_S], computeForwardKinematics=1,
                                     physicsClientId=self._client)
        return np.array(states[0][4]), np.array(states[1][4])

    def distance(self, q: np.ndarray) -> float:
        """Distance between the S's centre and the O's centre (the reward's ``d``)."""
        return float(np.linalg.norm(self.fk(q)[1] - self.o_centre))

    def close(self) -> None:
        if self._client >= 0:
            with contextlib.suppress(p.error):
                p.disconnect(physicsClientId=self._client)
            self._client = -1
