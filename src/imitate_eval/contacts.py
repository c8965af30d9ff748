"""The soles held on the ground: the contact set, and the projection of a configuration onto it.

The balance QP holds a contact sole's velocity at zero, which keeps the sole in place only to
first order: after a step that moved a leg or the base, the soles have drifted by the second
order of that motion. :meth:`ContactProjector.project` puts them back on their anchors (Gauss-
Newton on the sole pose errors, the floating base taking almost all of each correction) and
returns the corrected configuration with its :class:`~imitate_eval.kinematics.Kinematics`
snapshot and an outcome that says whether it succeeded: the simulation counts and flags every
projection that failed or did not converge (see ``docs/balance.md``, "Fallbacks").
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from enum import IntEnum
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from .balance import EQUALITY_TOL, SupportPolygon, support_polygon
from .balance_tasks import JOINT_LIMIT_TOL_RAD
from .kinematics import SIDES, Kinematics, KinematicsEvaluator
from .qp_kernels import (
    STEP_CONVERGED,
    STEP_CORRECTED,
    STEP_CORRECTED_RELEASED,
    STEP_FAILED,
    STEP_OUT_OF_ITERATIONS,
    STEP_WITHIN_TRIGGER,
    beyond_limits,
    projection_step,
)

if TYPE_CHECKING:
    from .robot import Robot

#: Projection: stop when every sole pose error is below this (m, rad), or after
#: PROJECTION_MAX_ITER Gauss-Newton iterations.
PROJECTION_TOL = 1e-7
PROJECTION_MAX_ITER = 4
#: A joint beyond its limit by more than the QP allows (JOINT_LIMIT_TOL_RAD), beyond rounding,
#: is a limit violation (rad).
LIMIT_VIOLATION_RAD = JOINT_LIMIT_TOL_RAD + 1e-9

Pose = tuple[np.ndarray, np.ndarray]
#: The first sole of each contact set (0 left, 1 right; the held soles are consecutive).
_FIRST_SOLE = {("left",): 0, ("right",): 1, ("left", "right"): 0}


@dataclass(frozen=True, eq=False)
class ContactSet:
    """The soles held fixed: their sides (in ``SIDES`` order), their goal poses in the world
    (``rotations`` ``(k, 3, 3)``, ``positions`` ``(k, 3)`` m: flat, on the ground) and the
    support polygon they make."""

    sides: tuple[str, ...]
    rotations: np.ndarray
    positions: np.ndarray
    polygon: SupportPolygon

    @classmethod
    def of(cls, robot: Robot, kind: str, anchors: Mapping[str, Pose]) -> ContactSet:
        """The soles of ``anchors`` (side -> pose ``(R, p)``) held at those poses; ``kind``:
        the support rectangle of each foot (``"fsr"`` or ``"sole"``)."""
        sides = tuple(side for side in SIDES if side in anchors)
        return cls(sides, np.array([anchors[side][0] for side in sides], dtype=float),
                   np.array([anchors[side][1] for side in sides], dtype=float),
                   support_polygon(robot, sides, kind, poses=anchors))

    def anchor(self, side: str) -> Pose:
        """The goal pose ``(R, p)`` of one held sole."""
        i = self.sides.index(side)
        return self.rotations[i], self.positions[i]

    def moved(self, rotation_z: np.ndarray, translation: np.ndarray) -> ContactSet:
        """The same contacts moved rigidly on the ground, ``x -> rotation_z x + translation``
        (a walk's step)."""
        # Batched, the same products as one sole at a time (numpy multiplies slice by slice).
        return ContactSet(self.sides, np.matmul(rotation_z, self.rotations),
                          np.matmul(rotation_z, self.positions[..., None])[..., 0] + translation,
                          self.polygon.transformed(rotation_z[:2, :2], translation[:2]))


class ProjectionOutcome(IntEnum):
    """How a projection ended."""

    #: No sole chain moved: nothing to correct, only the kinematics computed.
    NOT_CHECKED = 0
    #: The first error was below the trigger: left as it is.
    WITHIN_TRIGGER = 1
    #: Every sole within PROJECTION_TOL of its anchor.
    CONVERGED = 2
    #: Still off by more than PROJECTION_TOL after PROJECTION_MAX_ITER corrections (a fallback:
    #: the configuration of the last correction is kept).
    OUT_OF_ITERATIONS = 3
    #: A correction's equations could not be solved (a fallback: the configuration reached
    #: before it is kept).
    FAILED = 4


_NOT_CHECKED, _WITHIN_TRIGGER, _CONVERGED, _OUT_OF_ITERATIONS, _FAILED = ProjectionOutcome
#: The outcome of a projection that ends at an iteration returning this code.
_STEP_OUTCOMES = {STEP_CONVERGED: _CONVERGED, STEP_OUT_OF_ITERATIONS: _OUT_OF_ITERATIONS,
                  STEP_FAILED: _FAILED, STEP_WITHIN_TRIGGER: _WITHIN_TRIGGER}


class Projection(NamedTuple):
    """The result of :meth:`ContactProjector.project`.

    Attributes:
        q: ``(nq,)`` the configuration reached; ``kinematics`` its snapshot.
        outcome: a :class:`ProjectionOutcome`.
        released: a correction could close the soles only by moving joints held at a limit.
        beyond_limits: after a correction, a joint is beyond its limit by more than
            LIMIT_VIOLATION_RAD.
        error: the largest sole pose error left (m, rad; NaN when not checked).
    """

    q: np.ndarray
    kinematics: Kinematics
    outcome: ProjectionOutcome
    released: bool
    beyond_limits: bool
    error: float


class ContactProjector:
    """Projects configurations onto contact sets, for one robot.

    Each correction is the weighted least-norm solution of ``J dq = -error`` with the floating
    base's weight ``max(base_weight, 1e-6)`` against 1 for the joints, so the base takes almost
    all of it. Joints of the sole chains at a limit (within 1e-9 rad) are held still, so that no
    correction pushes them past it, unless the soles cannot be closed without them.
    """

    def __init__(self, robot: Robot, evaluator: KinematicsEvaluator, base_weight: float) -> None:
        self.evaluator = evaluator
        nv = int(robot.nv)
        weights = np.ones(nv)
        weights[:6] = max(base_weight, 1e-6)   # a tiny floor keeps the weights positive
        self.inverse_weights = 1.0 / weights
        lower = np.asarray(robot.lower_rad, dtype=float)
        upper = np.asarray(robot.upper_rad, dtype=float)
        # Only the joints of the sole chains count: a joint whose sole-Jacobian columns are zero
        # (arms, head) gets no correction anyway, held or not. The zero pattern is structural.
        snapshot = evaluator.at(robot.configuration(robot.initial_joint_angles()))
        chain = np.abs(snapshot.jacobians[:12, 6:]).max(axis=0) > 0
        self._at_upper = np.where(chain, upper - 1e-9, np.inf)
        self._at_lower = np.where(chain, lower + 1e-9, -np.inf)
        self._violation_upper = upper + LIMIT_VIOLATION_RAD
        self._violation_lower = lower - LIMIT_VIOLATION_RAD
        # Scratch buffers of one call (nothing returned refers to them).
        self._jacobians = np.zeros((12, nv))
        self._error = np.zeros(12)
        self._minus_dq = np.zeros(nv)

    def project(self, q: np.ndarray, contacts: ContactSet, *, check: bool = True,
                trigger: float = PROJECTION_TOL) -> Projection:
        """``q`` moved onto ``contacts``; a first error below ``trigger`` is left as it is, and
        once correcting, the iterations go down to PROJECTION_TOL. ``check=False`` only
        computes the kinematics (a step that moved no joint of the sole chains, whose sole
        poses are therefore unchanged)."""
        evaluator = self.evaluator
        sides = contacts.sides
        if not check or not sides:
            return Projection(q, evaluator.at(q), _NOT_CHECKED, False, False, math.nan)
        first_sole = _FIRST_SOLE[sides]
        inputs = evaluator.kernel_inputs
        released = corrected = False
        for iteration in range(PROJECTION_MAX_ITER + 1):
            evaluator.forward(q)
            # One compiled call: the placements, the errors, and unless they are small enough
            # (or this is the last iteration) the correction dq with J dq = -error, solved for
            # -dq (J (-dq) = error) and integrated backwards (the same step without negating
            # the error).
            placements, corrected_q = np.empty((2, 4, 4)), np.empty_like(q)
            code, largest = projection_step(
                *inputs, first_sole, contacts.rotations, contacts.positions, PROJECTION_TOL,
                trigger if iteration == 0 else -math.inf, iteration == PROJECTION_MAX_ITER,
                EQUALITY_TOL, q, self._at_upper, self._at_lower, self.inverse_weights,
                self._jacobians, self._error, self._minus_dq, placements, corrected_q)
            if code < STEP_CORRECTED:
                outcome = _STEP_OUTCOMES[code]
                break
            released = released or code == STEP_CORRECTED_RELEASED
            corrected = True
            q = corrected_q
        beyond = corrected and beyond_limits(q, self._violation_lower, self._violation_upper)
        return Projection(q, evaluator.finish(q, placements), outcome, released, beyond,
                          float(largest))


__all__ = ["ContactSet", "ContactProjector", "Projection", "ProjectionOutcome",
           "PROJECTION_TOL", "PROJECTION_MAX_ITER", "LIMIT_VIOLATION_RAD"]
