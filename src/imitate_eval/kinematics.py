"""One snapshot of the robot's kinematics at one configuration: sole poses, COM, Jacobians.

The balance stage reads the same few quantities many times per 20-ms step: the soles' poses
and Jacobians (contact rows, ground rows, the swing task, the contact projection), the centre of
mass and its Jacobian (COM rows, the COM-shift task, the recorded frames). A :class:`Kinematics`
holds them for one configuration, computed once by a :class:`KinematicsEvaluator`, and is passed
on explicitly: the QP builder, the mode transitions and the recorder read the snapshot they are
given, never a robot object that something else may have moved since (in the spirit of pink's
read-only ``Configuration``).

The evaluator owns its own Pinocchio ``Data`` and reads it through views of Pinocchio's memory
(``data.J``, ``data.Jcom``, ``data.com[0]``, the soles' ``data.oMf``), so that a snapshot costs
one forward pass, two frame placements and one COM Jacobian, plus one compiled pass that turns
the joint Jacobians into the soles' frame Jacobians on the robot's independent coordinates.
"""

from __future__ import annotations

import ctypes
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import pinocchio as pin

from .qp_kernels import read_sole_placements, sole_and_com_jacobians, sole_kinematics

if TYPE_CHECKING:
    from .robot import Robot

SIDES = ("left", "right")
_SIDE_INDEX = {"left": 0, "right": 1}


class Kinematics(NamedTuple):
    """The robot's kinematics at configuration ``q`` (a NamedTuple: immutable, and built at every
    balancer step, where a frozen dataclass's constructor costs three times as much).

    Attributes:
        q: ``(nq,)`` the configuration (floating base, then the independent joints).
        sole_placements: ``(2, 4, 4)`` world-from-sole transforms ``[R p; 0 1]``, left then
            right (m).
        com_m: ``(3,)`` the whole robot's centre of mass in the world (m).
        jacobians: ``(15, nv)`` world-axes Jacobians on the independent velocity ``v``: rows
            0-5 the left sole's origin (linear m/s, then angular rad/s, per unit of ``v``), 6-11
            the right sole's, 12-14 the COM's.

    The arrays belong to the snapshot (no later computation writes them).
    """

    q: np.ndarray
    sole_placements: np.ndarray
    com_m: np.ndarray
    jacobians: np.ndarray

    def sole_pose(self, side: str) -> tuple[np.ndarray, np.ndarray]:
        """``(R (3, 3), p (3,))`` of one sole in the world (views)."""
        placement = self.sole_placements[_SIDE_INDEX[side]]
        return placement[:3, :3], placement[:3, 3]

    def sole_jacobian(self, side: str) -> np.ndarray:
        """``(6, nv)``: the sole origin's linear then angular velocity per unit of ``v``."""
        start = 6 * _SIDE_INDEX[side]
        return self.jacobians[start:start + 6]

    @property
    def com_jacobian(self) -> np.ndarray:
        """``(3, nv)``: d com / d v in the world."""
        return self.jacobians[12:15]


class KinematicsEvaluator:
    """Computes :class:`Kinematics` snapshots of one robot.

    :meth:`at` is the whole snapshot. The contact projection, which iterates on the sole poses
    alone, uses its two halves: :meth:`sole_placements` (forward kinematics and the soles'
    poses at q) and :meth:`finish` (the Jacobians and the COM at the q of the last
    :meth:`sole_placements`), with :meth:`sole_jacobians` in between.
    """

    def __init__(self, robot: Robot) -> None:
        model = robot.model
        self.robot = robot
        self.model = model
        self._data = data = model.createData()
        self.nv = int(robot.nv)
        self._expand = robot.expand_configuration
        # The views below track Pinocchio's memory of this Data (eigenpy shares it): fixed-size
        # members, written in place by every computation.
        self._joint_jacobians = data.J
        self._com_jacobian = data.Jcom
        self._com = data.com[0]
        self._sole_frames = tuple(model.getFrameId(robot.sole_frames[side], pin.FrameType.BODY)
                                  for side in SIDES)
        q0 = robot.full_configuration(robot.configuration(robot.initial_joint_angles()))
        pin.computeJointJacobians(model, data, q0)
        views = []
        for fid in self._sole_frames:
            placement = pin.updateFramePlacement(model, data, fid)
            del placement
            views += [data.oMf[fid].rotation, data.oMf[fid].translation]
        self._sole_views = tuple(views)
        # Columns of each sole's chain: the joints supporting its parent joint.
        support = np.zeros((2, model.nv), dtype=np.bool_)
        for s, fid in enumerate(self._sole_frames):
            for joint in model.supports[model.frames[fid].parentJoint]:
                start, width = model.idx_vs[joint], model.nvs[joint]
                support[s, start:start + width] = True
        self._support = support
        # Robot.velocity_map has one non-zero per row (a mimic joint follows one master).
        velocity_map = np.asarray(robot.velocity_map, dtype=float)
        if (np.count_nonzero(velocity_map, axis=1) != 1).any():
            raise ValueError(f"{robot.name}: every full velocity coordinate must follow exactly "
                             "one independent coordinate")
        self._fold_column = np.argmax(velocity_map != 0.0, axis=1).astype(np.int64)
        self._fold_multiplier = velocity_map[np.arange(model.nv), self._fold_column].copy()
        #: What the compiled kernels read after :meth:`forward`: the soles' rotation and
        #: origin views (left, right), the joint and COM Jacobian views, the soles' chain
        #: columns and the folding onto the independent coordinates.
        self.kernel_inputs = (*self._sole_views, self._joint_jacobians, self._com_jacobian,
                              self._support, self._fold_column, self._fold_multiplier)

    def forward(self, q: np.ndarray) -> None:
        """The forward pass at ``q`` (joint placements and Jacobians, the soles' placements)
        into the evaluator's Pinocchio data, which :attr:`kernel_inputs` view, and which
        :meth:`finish` completes."""
        model, data = self.model, self._data
        pin.computeJointJacobians(model, data, self._expand(q))
        for fid in self._sole_frames:
            pin.updateFramePlacement(model, data, fid)

    def sole_placements(self, q: np.ndarray) -> np.ndarray:
        """``(2, 4, 4)`` the soles' poses at ``q``; the evaluator's Pinocchio data is left at q
        (forward kinematics and joint Jacobians) for :meth:`sole_jacobians` and :meth:`finish`."""
        self.forward(q)
        placements = np.empty((2, 4, 4))
        read_sole_placements(*self._sole_views, placements)
        return placements

    def sole_jacobians(self, placements: np.ndarray, out: np.ndarray) -> np.ndarray:
        """``(12, nv)`` the soles' Jacobians (rows as in :class:`Kinematics`) at the q of the last
        :meth:`sole_placements`, whose result ``placements`` is; written into ``out``."""
        sole_and_com_jacobians(self._joint_jacobians, self._com_jacobian, placements,
                               self._support, self._fold_column, self._fold_multiplier, False,
                               out)
        return out

    def finish(self, q: np.ndarray, placements: np.ndarray) -> Kinematics:
        """The snapshot at ``q``, the configuration of the last :meth:`sole_placements`, whose
        result ``placements`` is."""
        pin.jacobianCenterOfMass(self.model, self._data, False)   # on the placements above
        jacobians = np.empty((15, self.nv))
        sole_and_com_jacobians(self._joint_jacobians, self._com_jacobian, placements,
                               self._support, self._fold_column, self._fold_multiplier, True,
                               jacobians)
        return Kinematics(q, placements, self._com.copy(), jacobians)

    def at(self, q: np.ndarray) -> Kinematics:
        """The whole snapshot at configuration ``q`` ``(nq,)`` (:meth:`sole_placements` and
        :meth:`finish` in one)."""
        model, data = self.model, self._data
        pin.computeJointJacobians(model, data, self._expand(q))
        for fid in self._sole_frames:
            pin.updateFramePlacement(model, data, fid)
        pin.jacobianCenterOfMass(model, data, False)
        placements, jacobians = np.empty((2, 4, 4)), np.empty((15, self.nv))
        rotation_left, position_left, rotation_right, position_right = self._sole_views
        sole_kinematics(rotation_left, position_left, rotation_right, position_right,
                        self._joint_jacobians, self._com_jacobian, self._support,
                        self._fold_column, self._fold_multiplier, placements, jacobians)
        return Kinematics(q, placements, self._com.copy(), jacobians)


#: Bytes of one frame placement in Pinocchio's ``data.oMf`` (an SE3: the rotation's 9 doubles
#: column by column, then the translation's 3), as :func:`placement_table` checks.
_SE3_BYTES = 96


def _address(array: np.ndarray) -> int:
    return array.__array_interface__["data"][0]


def placement_table(model, data) -> np.ndarray | None:
    """A read-only ``(model.nframes, 12)`` view of every frame placement of ``data.oMf``: row i
    is frame i's rotation, column by column (``row[:9].reshape(3, 3, order="F")``), then its
    translation; updated in place by each forward pass, like the views of one placement.

    Copying a few frames' placements one by one (``data.oMf[i].rotation``) costs ~1.5 us each,
    more than the forward pass itself when a batch reads a dozen frames per configuration; one
    indexed copy of these rows costs ~2 us in all. The view assumes the layout of Pinocchio's
    placements in memory (one contiguous vector of SE3, column-major); every frame's own
    rotation and translation views are checked to sit exactly where it puts them, and None is
    returned where they do not (the caller then copies frame by frame). ``data`` must outlive
    the view (which does not own the memory).
    """
    n = int(model.nframes)
    if n == 0:
        return None
    base = _address(data.oMf[0].rotation)
    for i in range(n):
        placement = data.oMf[i]
        rotation, translation = placement.rotation, placement.translation
        if (rotation.dtype != np.float64 or rotation.strides != (8, 24)
                or translation.dtype != np.float64 or translation.strides != (8,)
                or _address(rotation) != base + _SE3_BYTES * i
                or _address(translation) != base + _SE3_BYTES * i + 72):
            return None
    memory = (ctypes.c_double * (12 * n)).from_address(base)
    table = np.frombuffer(memory, dtype=np.float64).reshape(n, 12)
    table.flags.writeable = False
    return table


__all__ = ["Kinematics", "KinematicsEvaluator", "placement_table"]
