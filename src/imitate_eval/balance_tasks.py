"""The parts of the balance QP (paper section 5, eqs. 34-41): tasks (cost terms) and constraints.

Each part computes its own rows from a :class:`~imitate_eval.kinematics.Kinematics` snapshot and
names them; :func:`imitate_eval.balance.build_qp` only stacks what the parts return, in the
order they are given (in the spirit of pink's tasks and limits). A part says which of five
forms it takes through its ``form``:

* ``"coordinate_task"``: ``weight/2 |v[start:stop] - target|^2`` (diagonal in v: the joints'
  target velocities of eq. (34), the floating base's small weight);
* ``"output_task"``: ``weight/2 |J v - target|^2`` with a ``(k, nv)`` J (the COM shift, the
  swing sole): the QP gets k output variables ``y = J v``, so that its cost stays diagonal;
* ``"equality"``: rows ``A v = b`` (the soles in contact, eq. 35);
* ``"inequality"``: rows ``G v <= h`` (the ground under a swinging sole, the COM inside the
  support polygon, eqs. 36 and 38-41), written by ``fill(kinematics, rows, rhs)`` into the
  QP's own arrays (``rows()`` returns them alone);
* ``"bounds"``: ``lower <= v <= upper`` over all of v (the joints' position and velocity
  limits, eq. 36; the floating base is unbounded), named by ``bound_names()``.

Every part has a ``key``: what the QP's shape and names depend on (its form, name, size and
weight), so that the assembler lays out a QP of the same shape once and reuses the layout; and
``row_names()``, called only when the layout is made. A new task or constraint is a new class
with these members; nothing else is edited (see ``docs/balance.md``, "Adding a task").
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from .kinematics import Kinematics
from .qp_kernels import com_polygon_rows, ground_row, joint_velocity_bounds

if TYPE_CHECKING:
    from .balance import SupportPolygon

#: Names of the six rows of a sole's velocity (world-aligned linear, then angular).
TWIST_AXES = ("vx", "vy", "vz", "wx", "wy", "wz")

#: A joint beyond its limit by less than this (rad) counts as at the limit, so that v = 0 stays
#: feasible after a contact projection that left it a hair beyond.
JOINT_LIMIT_TOL_RAD = 1e-6


# --------------------------------------------------------------------------------- tasks


class CoordinateTask(NamedTuple):
    """``weight/2 |v[start:stop] - target|^2``; ``target`` ``(stop - start,)`` (None: zero). A
    NamedTuple: the joints' task is made anew at every balancer step."""

    name: str
    start: int
    stop: int
    weight: float
    target: np.ndarray | None = None

    form = "coordinate_task"

    @property
    def key(self) -> tuple:
        return (self.form, self.name, self.start, self.stop, self.weight)

    def row_names(self) -> tuple[str, ...]:
        return ()


def joint_velocity_task(target_velocity: np.ndarray) -> CoordinateTask:
    """Eq. (34): ``1/2 sum_j (v_j - v_target_j)^2`` over the joints, ``(n_joints,)`` rad/s."""
    return CoordinateTask("joints", 6, 6 + target_velocity.shape[0], 1.0, target_velocity)


@functools.cache
def base_velocity_task(weight: float) -> CoordinateTask:
    """``weight/2 |v_base|^2``: a small weight leaves the floating base nearly free (the contacts
    pin it down)."""
    return CoordinateTask("base", 0, 6, float(weight))


@dataclass(frozen=True)
class ComVelocityTask:
    """``weight/2 |J_xy v - v_com|^2``: the COM's ground projection moves towards ``goal_xy_m``
    at ``gain_per_s`` times the distance, capped at ``max_speed_m_s`` (the shift before a lift,
    paper 4.2)."""

    goal_xy_m: np.ndarray
    gain_per_s: float
    max_speed_m_s: float
    weight: float

    form = "output_task"
    name = "com_shift"

    @property
    def key(self) -> tuple:
        return (self.form, self.name, 2, self.weight)

    def row_names(self) -> tuple[str, ...]:
        return ("com_shift:x", "com_shift:y")

    def velocity_xy(self, kinematics: Kinematics) -> np.ndarray:
        """``(2,)`` m/s: the desired COM velocity at this snapshot."""
        velocity_xy = self.gain_per_s * (np.asarray(self.goal_xy_m, float) - kinematics.com_m[:2])
        speed = float(np.hypot(*velocity_xy))
        if speed > self.max_speed_m_s:
            velocity_xy *= self.max_speed_m_s / speed
        return velocity_xy

    def rows(self, kinematics: Kinematics) -> tuple[np.ndarray, np.ndarray]:
        return kinematics.com_jacobian[:2], self.velocity_xy(kinematics)


@dataclass(frozen=True)
class SoleTwistTask:
    """``weight/2 |J_sole v - twist|^2``: a swinging sole follows the world twist ``(6,)`` (m/s,
    then rad/s; the landing, paper 4.4)."""

    side: str
    twist_world: np.ndarray
    weight: float

    form = "output_task"

    @property
    def name(self) -> str:
        return f"swing:{self.side}"

    @property
    def key(self) -> tuple:
        return (self.form, self.name, 6, self.weight)

    def row_names(self) -> tuple[str, ...]:
        return tuple(f"swing:{self.side}:{axis}" for axis in TWIST_AXES)

    def rows(self, kinematics: Kinematics) -> tuple[np.ndarray, np.ndarray]:
        return kinematics.sole_jacobian(self.side), np.asarray(self.twist_world, float)


# --------------------------------------------------------------------------- constraints


class InequalityRows:
    """For an inequality part: ``rows(kinematics)`` from its ``fill`` (which writes ``(m,
    nv)`` rows and ``(m,)`` right-hand sides into arrays it is given, the assembler's)."""

    def rows(self, kinematics: Kinematics) -> tuple[np.ndarray, np.ndarray]:
        m = len(self.row_names())
        rows, rhs = np.empty((m, kinematics.jacobians.shape[1])), np.empty(m)
        self.fill(kinematics, rows, rhs)
        return rows, rhs

_SOLE_ROWS = {("left",): slice(0, 6), ("right",): slice(6, 12), ("left", "right"): slice(0, 12)}
_SIDE = {"left": 0, "right": 1}


@dataclass(frozen=True)
class SoleContacts:
    """Eq. (35): each sole in ``sides`` is flat and fixed, ``J_sole v = 0`` (6 rows a sole)."""

    sides: tuple[str, ...]
    _zeros: np.ndarray = field(init=False, repr=False, compare=False)
    _rows: slice = field(init=False, repr=False, compare=False)

    form = "equality"

    def __post_init__(self) -> None:
        if self.sides not in _SOLE_ROWS:
            raise ValueError(f"contact sides must be ('left',), ('right',) or ('left', 'right'), "
                             f"got {self.sides!r}")
        zeros = np.zeros(6 * len(self.sides))
        zeros.flags.writeable = False
        object.__setattr__(self, "_zeros", zeros)
        object.__setattr__(self, "_rows", _SOLE_ROWS[self.sides])

    @property
    def key(self) -> tuple:
        return (self.form, "contact", self.sides)

    def row_names(self) -> tuple[str, ...]:
        return tuple(f"contact:{side}:{axis}" for side in self.sides for axis in TWIST_AXES)

    def rows(self, kinematics: Kinematics) -> tuple[np.ndarray, np.ndarray]:
        # The snapshot's own rows (the left and right soles are stored one after the other).
        return kinematics.jacobians[self._rows], self._zeros


@dataclass(frozen=True)
class GroundClearance(InequalityRows):
    """A swinging sole stays at or above the ground after one period: ``z + dt J_z v >= 0``,
    written ``-dt J_z v <= max(z, 0)`` (a sole already below keeps ``v = 0`` feasible)."""

    side: str
    dt_s: float

    form = "inequality"

    @property
    def key(self) -> tuple:
        return (self.form, "ground", self.side)

    def row_names(self) -> tuple[str, ...]:
        return (f"ground:{self.side}",)

    def fill(self, kinematics: Kinematics, rows: np.ndarray, rhs: np.ndarray) -> None:
        ground_row(kinematics.jacobians, kinematics.sole_placements, _SIDE[self.side],
                   self.dt_s, rows, rhs)


@dataclass(frozen=True)
class ComInPolygon(InequalityRows):
    """Eqs. (36), (38)-(41), one row per polygon edge ``n_i . p <= b_i``:
    ``dt n_i . J_xy v <= max(b_i - d_s - n_i . c_xy, 0)``.

    Further than ``d_s`` inside edge i, the COM projection may move outwards but not past the
    line ``d_s`` inside the edge within one period; in the band (right-hand side clipped to 0)
    the row is ``n_i . J_xy v <= 0``, eqs. (40)-(41) exactly. The clipping keeps ``v = 0``
    feasible, so a COM that starts in the band never makes the QP infeasible.
    """

    polygon: SupportPolygon
    margin_m: float
    dt_s: float

    form = "inequality"

    @property
    def key(self) -> tuple:
        return (self.form, "com", len(self.polygon.offsets_m))

    def row_names(self) -> tuple[str, ...]:
        return tuple(f"com:edge{i}" for i in range(len(self.polygon.offsets_m)))

    def fill(self, kinematics: Kinematics, rows: np.ndarray, rhs: np.ndarray) -> None:
        com_polygon_rows(self.polygon.normals, self.polygon.offsets_m, kinematics.com_m,
                         kinematics.jacobians, self.margin_m, self.dt_s, rows, rhs)


class JointLimits:
    """Eq. (36): ``lower <= q + v dt <= upper`` and ``|v| <= v_max`` for every joint, as bounds
    on v (the floating base unbounded). A joint already outside its range must head back in,
    at up to ``v_max``, so the box is never empty; a joint within ``JOINT_LIMIT_TOL_RAD``
    beyond its limit counts as at it."""

    form = "bounds"

    def __init__(self, joint_names: tuple[str, ...], lower_rad: np.ndarray,
                 upper_rad: np.ndarray, velocity_limit_rad_s: np.ndarray, dt_s: float) -> None:
        self.joint_names = tuple(joint_names)
        self.dt_s = float(dt_s)
        self.lower_rad = np.asarray(lower_rad, dtype=float)
        self.upper_rad = np.asarray(upper_rad, dtype=float)
        self.velocity_limit_rad_s = np.asarray(velocity_limit_rad_s, dtype=float)
        # v <= (upper + tol - q) / dt and -v <= (q - lower + tol) / dt, each within +-v_max.
        self.upper_over_dt = (self.upper_rad + JOINT_LIMIT_TOL_RAD) / self.dt_s
        self.lower_over_dt = (self.lower_rad - JOINT_LIMIT_TOL_RAD) / self.dt_s
        self.key = (self.form, "joint_limits", len(self.joint_names))
        self._nv = 6 + len(self.joint_names)

    @classmethod
    def of(cls, robot, dt_s: float) -> JointLimits:
        return cls(robot.joint_names, robot.lower_rad, robot.upper_rad,
                   robot.velocity_limit_rad_s, dt_s)

    def bound_names(self) -> tuple[tuple[str, ...], tuple[str, ...]]:
        """Names of the upper and of the lower bound of each coordinate of v ("" for the
        base's, which are infinite)."""
        base = ("",) * 6
        return (base + tuple(f"joint_max:{name}" for name in self.joint_names),
                base + tuple(f"joint_min:{name}" for name in self.joint_names))

    def bounds(self, kinematics: Kinematics) -> tuple[np.ndarray, np.ndarray]:
        """``(lower (nv,), upper (nv,))`` rad/s (m/s for the base: +-inf)."""
        lower, upper = np.empty(self._nv), np.empty(self._nv)
        joint_velocity_bounds(kinematics.q, self.dt_s, self.upper_over_dt,
                              self.lower_over_dt, self.velocity_limit_rad_s, lower, upper)
        return lower, upper


# ------------------------------------------------------------------ the balancer's parts


def imitation_tasks(target_velocity: np.ndarray, base_weight: float, *extra) -> tuple:
    """The tasks of eq. (34): the joints' target velocities ``(n_joints,)`` rad/s and the
    floating base's small weight, then ``extra`` tasks (a mode's COM shift or swing sole)."""
    return (joint_velocity_task(target_velocity), base_velocity_task(base_weight), *extra)


@functools.cache
def _sole_contacts(sides: tuple[str, ...]) -> SoleContacts:
    return SoleContacts(sides)


def support_constraints(sides: tuple[str, ...], polygon: SupportPolygon, joint_limits: JointLimits,
                        margin_m: float) -> tuple:
    """The constraints of the soles ``sides`` in contact (eqs. 35-41): those soles held, the
    joint limits, the ground under the other sole, the COM inside ``polygon`` by ``margin_m``."""
    dt = joint_limits.dt_s
    swinging = tuple(GroundClearance(side, dt) for side in ("left", "right")
                     if side not in sides)
    return (_sole_contacts(tuple(sides)), joint_limits, *swinging,
            ComInPolygon(polygon, margin_m, dt))


__all__ = ["imitation_tasks", "support_constraints", "CoordinateTask", "ComVelocityTask",
           "SoleTwistTask", "SoleContacts", "GroundClearance", "ComInPolygon", "JointLimits",
           "joint_velocity_task", "base_velocity_task", "JOINT_LIMIT_TOL_RAD", "TWIST_AXES"]
