"""The velocity-level balance QP of paper section 5 (eqs. 34-41): build it, then solve it.

At every balancer period ``dt`` the robot's generalised velocity ``v`` (floating base first, then
the actuated joints, ``nv = 6 + n_joints``) is the solution of

    min  1/2 ||v_j - v_target||^2 + 1/2 w_b ||v_base||^2 (+ optional COM / swing-foot tasks)  (34)
    s.t. J_sole v = 0 for every sole in contact (flat and fixed)                              (35)
         n_i . (c_xy + J_xy v dt) <= b_i - d_s for every support-polygon edge i                (36)
         joint position limits after one period and velocity limits                          (36)

The problem is assembled from its parts (:mod:`imitate_eval.balance_tasks`: each task and
constraint computes and names its own rows from a :class:`~imitate_eval.kinematics.Kinematics`
snapshot) by :func:`build_qp`, into one representation, :class:`BalanceQP`: a diagonal cost over
``z = (v, y)`` (``y`` the outputs ``J v`` of the tasks that are not diagonal in v), equality and
inequality rows and bounds on z. The structured solver reads it directly, Clarabel reads it as
cones, and :meth:`BalanceQP.dense` writes the same problem in v alone (``P``, ``q``, ``A_eq``,
``G``, ``h``) for the tests and for anyone checking an answer by hand.

:func:`solve_qp` solves it by a dual active set on that structure (Newton steps that are the
closed form of the equality-constrained problem with the clipped coordinates held; the arms and
head, in no contact row, separate and are clipped), warm-started from the previous step, then
from zero multipliers, and otherwise with Clarabel, whose answer the structured solver then
polishes from Clarabel's own multipliers. Every answer is checked against the KKT conditions.
The support polygon is general (any convex polygon, edges in any direction: after a walk's turn
the feet are no longer aligned with the world axes); for one foot it is the paper's rectangle.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from . import qp_kernels
from .errors import SolverError
from .kinematics import Kinematics

#: Inequality slack tolerated in a certified answer (rad/s- or m-scaled rows).
FEASIBILITY_TOL = 1e-10

#: Relative residual of the equality rows above which an answer is not accepted.
EQUALITY_TOL = 1e-9

#: Most negative multiplier of a tight inequality still accepted as >= 0 (KKT check).
MULTIPLIER_TOL = 1e-9

#: Newton iterations of the structured dual solver before it gives up on the previous step's
#: multipliers; on a start from zero multipliers (without a warm start, or after one failed)
#: and on the polish of Clarabel's answer, a larger budget (rarely used, and still far cheaper
#: than Clarabel).
DUAL_MAX_SOLVES = 12
RESTART_MAX_SOLVES = 60
POLISH_MAX_SOLVES = 60

#: Largest KKT residual, relative to the problem's scale, of a Clarabel answer with status
#: ``AlmostSolved`` that is still accepted (and counted as a fallback); above it, SolverError.
ALMOST_SOLVED_KKT_TOL = 1e-6


@dataclass(frozen=True)
class SupportPolygon:
    """A convex support polygon on the ground plane (world x-y, metres).

    Attributes:
        vertices_m: ``(k, 2)`` corners, counter-clockwise.
        normals: ``(k, 2)`` outward unit normals; edge i runs from vertex i to vertex i+1.
        offsets_m: ``(k,)``; a point p is inside iff ``normals @ p <= offsets_m`` row by row.
    """

    vertices_m: np.ndarray
    normals: np.ndarray
    offsets_m: np.ndarray

    @classmethod
    def from_points(cls, points_xy_m: np.ndarray) -> SupportPolygon:
        """The convex hull of ``(m, 2)`` points (Andrew's monotone chain)."""
        pts = np.unique(np.asarray(points_xy_m, dtype=float).round(12), axis=0)
        if len(pts) < 3:
            raise ValueError(f"a support polygon needs 3 distinct points, got {len(pts)}")

        def cross(o, a, b) -> float:
            return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

        lower: list[np.ndarray] = []
        for p in pts:
            while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
                lower.pop()
            lower.append(p)
        upper: list[np.ndarray] = []
        for p in pts[::-1]:
            while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
                upper.pop()
            upper.append(p)
        vertices = np.array(lower[:-1] + upper[:-1])
        if len(vertices) < 3:
            raise ValueError("the support points are collinear")
        return cls._from_ccw(vertices)

    @classmethod
    def _from_ccw(cls, vertices_m: np.ndarray) -> SupportPolygon:
        edges = np.roll(vertices_m, -1, axis=0) - vertices_m
        # Outward normal of a counter-clockwise edge (ex, ey) is (ey, -ex).
        normals = np.column_stack([edges[:, 1], -edges[:, 0]])
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        offsets = np.einsum("ij,ij->i", normals, vertices_m)
        return cls(vertices_m, normals, offsets)

    def transformed(self, rotation_2d: np.ndarray, translation_m: np.ndarray) -> SupportPolygon:
        """The same polygon moved rigidly: ``p -> rotation_2d @ p + translation_m``."""
        vertices = self.vertices_m @ rotation_2d.T + translation_m
        normals = self.normals @ rotation_2d.T
        return SupportPolygon(vertices, normals, np.einsum("ij,ij->i", normals, vertices))

    def signed_distance(self, points_xy_m: np.ndarray) -> np.ndarray:
        """Signed distance ``(...,)`` of ``(..., 2)`` points to the boundary (> 0 inside), m."""
        pts = np.asarray(points_xy_m, dtype=float)
        slack = self.offsets_m - np.einsum("...j,kj->...k", pts, self.normals)
        inside_distance = slack.min(axis=-1)
        # Outside: distance to the nearest edge segment (the half-plane slack underestimates it
        # near a vertex).
        a = self.vertices_m
        ab = np.roll(a, -1, axis=0) - a
        ap = pts[..., None, :] - a
        t = np.clip(np.einsum("...kj,kj->...k", ap, ab) / np.einsum("kj,kj->k", ab, ab), 0, 1)
        nearest = a + t[..., None] * ab
        outside_distance = np.linalg.norm(pts[..., None, :] - nearest, axis=-1).min(axis=-1)
        return np.where(inside_distance >= 0, inside_distance, -outside_distance)


def sole_corners_world(robot, side: str, kind: str, pose=None) -> np.ndarray:
    """``(4, 2)`` world x-y corners of one sole's support rectangle (counter-clockwise in the sole).

    ``pose`` is the sole's ``(R, p)`` in the world; by default the robot's current one.
    """
    x_min, x_max, y_min, y_max = robot.support_rectangle(side, polygon=kind)
    rotation, position = robot.frame_pose(robot.sole_frames[side]) if pose is None else pose
    corners_sole = np.array([[x_min, y_min, 0.0], [x_max, y_min, 0.0],
                             [x_max, y_max, 0.0], [x_min, y_max, 0.0]])
    return (corners_sole @ np.asarray(rotation).T + np.asarray(position))[:, :2]


def support_polygon(robot, contacts: tuple[str, ...], kind: str = "fsr",
                    poses: dict | None = None) -> SupportPolygon:
    """Support polygon of the soles in ``contacts``: one sole's rectangle, or the convex hull of
    both (paper section 5). ``poses`` maps side to a sole pose ``(R, p)`` (default: current)."""
    if not contacts:
        raise ValueError("a support polygon needs at least one sole in contact")
    points = np.vstack([sole_corners_world(robot, side, kind,
                                           None if poses is None else poses[side])
                        for side in contacts])
    return SupportPolygon.from_points(points)



# ------------------------------------------------------------------------------- the QP


@dataclass(frozen=True, eq=False)
class QPLayout:
    """What a :class:`BalanceQP` of one shape has in common with every other of that shape:
    sizes, names and the cost's weights (built once per shape by :func:`build_qp`; the arrays
    are read-only, shared by the QPs of that shape).

    Attributes:
        nv: velocity coordinates v; ``size`` = nv + the task outputs y.
        weights: ``(size,)`` the cost's diagonal; ``inverse_weights`` ``1 / weights``, or None
            when a weight is 0 (then only Clarabel applies).
        labels_eq, labels_ineq: names of the equality rows and of the inequality rows.
        labels_upper, labels_lower: ``(size,)`` names of each coordinate's bounds ("" where
            there is none).
        coordinate_names: ``(size,)`` the coordinates (``base:0..5``, the joints, the outputs).
        n_outputs: rows of the tasks that are outputs y (the last ``n_outputs`` equality rows
            define them: ``J v - y = 0``).
        inequality_rows: the first inequality row of each inequality part -> its row count.
    """

    nv: int
    size: int
    weights: np.ndarray
    inverse_weights: np.ndarray | None
    labels_eq: tuple[str, ...]
    labels_ineq: tuple[str, ...]
    labels_upper: tuple[str, ...]
    labels_lower: tuple[str, ...]
    coordinate_names: tuple[str, ...]
    n_outputs: int
    inequality_rows: dict[int, int]


class BalanceQP(NamedTuple):
    """``min 1/2 sum_i weights_i z_i^2 + linear' z`` s.t. ``eq_rows z = eq_rhs``, ``ineq_rows z
    <= ineq_rhs``, ``lower <= z <= upper``, with ``z = (v, y)``.

    ``v`` ``(nv,)`` is the robot's generalised velocity (floating base in Pinocchio's
    convention, then the joints in ``robot.joint_names`` order, rad/s); ``y`` the outputs of the
    non-diagonal tasks, ``y = J_task v`` (their last ``n_outputs`` equality rows), each task's
    ``w/2 |J v - t|^2`` being ``w/2 |y|^2 - w t'y`` plus a constant. Shapes: ``eq_rows``
    ``(m, size)``, ``ineq_rows`` ``(p, size)``, the rest ``(size,)`` or per row. The arrays are
    this QP's own (fresh at every build, or read-only ones shared with the snapshot and the
    layout): nothing overwrites them later. A NamedTuple, built every 20 ms.
    """

    layout: QPLayout
    linear: np.ndarray
    eq_rows: np.ndarray
    eq_rhs: np.ndarray
    ineq_rows: np.ndarray
    ineq_rhs: np.ndarray
    lower: np.ndarray
    upper: np.ndarray

    @property
    def nv(self) -> int:
        return self.layout.nv

    @property
    def weights(self) -> np.ndarray:
        return self.layout.weights

    @property
    def labels_eq(self) -> tuple[str, ...]:
        return self.layout.labels_eq

    @property
    def labels_ineq(self) -> tuple[str, ...]:
        return self.layout.labels_ineq

    def objective(self, z: np.ndarray) -> float:
        """The cost at ``z`` ``(size,)`` (up to the tasks' constants)."""
        return float(0.5 * np.dot(self.layout.weights * z, z) + np.dot(self.linear, z))

    def dense(self) -> DenseQP:
        """The same problem in v alone: the outputs eliminated (``P = diag(w_v) + sum_task w
        J'J``, ``q = linear_v + J' linear_y``), the bounds written as rows (the upper bounds
        first, then the lower ones, each in coordinate order, then the inequality rows)."""
        layout, nv, k = self.layout, self.layout.nv, self.layout.n_outputs
        n_eq = self.eq_rows.shape[0] - k
        if self.ineq_rows[:, nv:].any():
            raise ValueError("an inequality row on a task output has no form in v alone")
        task_rows = self.eq_rows[n_eq:, :nv]
        task_weights = layout.weights[nv:]
        P = np.diag(layout.weights[:nv]) + task_rows.T @ (task_weights[:, None] * task_rows)
        q = self.linear[:nv] + task_rows.T @ self.linear[nv:]
        upper = np.flatnonzero(np.isfinite(self.upper[:nv]))
        lower = np.flatnonzero(np.isfinite(self.lower[:nv]))
        eye = np.eye(nv)
        G = np.vstack([eye[upper], -eye[lower], self.ineq_rows[:, :nv]])
        h = np.concatenate([self.upper[upper], -self.lower[lower], self.ineq_rhs])
        labels = (tuple(layout.labels_upper[i] for i in upper)
                  + tuple(layout.labels_lower[i] for i in lower) + layout.labels_ineq)
        return DenseQP(P, q, self.eq_rows[:n_eq, :nv], self.eq_rhs[:n_eq], G, h,
                       layout.labels_eq[:n_eq], labels)


class DenseQP(NamedTuple):
    """``min 1/2 v'Pv + q'v`` s.t. ``A_eq v = b_eq``, ``G v <= h`` (:meth:`BalanceQP.dense`)."""

    P: np.ndarray
    q: np.ndarray
    A_eq: np.ndarray
    b_eq: np.ndarray
    G: np.ndarray
    h: np.ndarray
    labels_eq: tuple[str, ...]
    labels_ineq: tuple[str, ...]


#: Layouts by (nv, the constraints' keys), then by the tasks' keys.
_LAYOUTS: dict[tuple, dict[tuple, QPLayout]] = {}


def _layout(nv: int, tasks: Sequence, constraints: Sequence) -> QPLayout:
    coordinate_names = [f"base:{i}" for i in range(min(6, nv))] + [
        f"v{i}" for i in range(6, nv)]
    weights = np.zeros(nv)
    covered = np.zeros(nv, dtype=bool)
    output_weights, output_names = [], []
    for task in tasks:
        if task.form == "coordinate_task":
            if not 0 <= task.start < task.stop <= nv:
                raise ValueError(f"task {task.name}: coordinates {task.start}..{task.stop - 1} "
                                 f"outside v ({nv} coordinates)")
            if covered[task.start:task.stop].any():
                raise ValueError(f"task {task.name} weighs coordinates another task weighs")
            covered[task.start:task.stop] = True
            weights[task.start:task.stop] = task.weight
        elif task.form == "output_task":
            if task.weight > 0.0:      # a zero weight adds nothing
                names = task.row_names()
                output_weights += [task.weight] * len(names)
                output_names += names
        else:
            raise ValueError(f"{type(task).__name__} is not a task (form {task.form!r})")
    k = len(output_names)
    size = nv + k
    labels_eq, labels_ineq = [], []
    inequality_rows = {}
    upper_names, lower_names = [""] * size, [""] * size
    for constraint in constraints:
        if constraint.form == "equality":
            labels_eq += constraint.row_names()
        elif constraint.form == "inequality":
            names = constraint.row_names()
            inequality_rows[len(labels_ineq)] = len(names)
            labels_ineq += names
        elif constraint.form == "bounds":
            uppers, lowers = constraint.bound_names()
            for i, (u, lo) in enumerate(zip(uppers, lowers, strict=True)):
                if (u and upper_names[i]) or (lo and lower_names[i]):
                    raise ValueError(f"two bounds parts bound coordinate {i}")
                upper_names[i] = u or upper_names[i]
                lower_names[i] = lo or lower_names[i]
                if u or lo:
                    coordinate_names[i] = (u or lo).split(":", 1)[-1]
        else:
            raise ValueError(f"{type(constraint).__name__} is not a constraint "
                             f"(form {constraint.form!r})")
    weights = np.concatenate([weights, output_weights])
    weights.flags.writeable = False
    inverse = None
    if (weights > 0.0).all():
        inverse = 1.0 / weights
        inverse.flags.writeable = False
    return QPLayout(nv, size, weights, inverse, tuple(labels_eq) + tuple(output_names),
                    tuple(labels_ineq), tuple(upper_names), tuple(lower_names),
                    tuple(coordinate_names) + tuple(output_names), k, inequality_rows)


def _stack(parts: list, columns: int, nv: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows ``(m, columns)`` and right-hand sides ``(m,)`` of ``(rows (r, nv), rhs (r,))``
    pairs, one under the other (the columns beyond nv zero)."""
    if len(parts) == 1 and columns == nv:
        return parts[0]
    m = sum(rows.shape[0] for rows, _ in parts)
    stacked = np.zeros((m, columns))
    rhs = np.empty(m)
    start = 0
    for rows, values in parts:
        stop = start + rows.shape[0]
        stacked[start:stop, :nv] = rows
        rhs[start:stop] = values
        start = stop
    return stacked, rhs


_NO_ROWS_RHS = np.zeros(0)
_NO_ROWS_RHS.flags.writeable = False
#: The last constraints tuple given to build_qp and the layouts of its keys: the simulation
#: passes the same tuple until its contacts change, so their keys are read once (one
#: reference swap: safe across threads).
_LAST_CONSTRAINTS: tuple = ((), 0, {})


def _layouts_of(nv: int, constraints: Sequence) -> dict[tuple, QPLayout]:
    global _LAST_CONSTRAINTS
    last, last_nv, layouts = _LAST_CONSTRAINTS
    if constraints is not last or nv != last_nv:
        key = (nv, *[constraint.key for constraint in constraints])
        layouts = _LAYOUTS.setdefault(key, {})
        _LAST_CONSTRAINTS = (constraints, nv, layouts)
    return layouts


def qp_layout(nv: int, tasks: Sequence, constraints: Sequence) -> QPLayout:
    """The layout of the QP of ``tasks`` and ``constraints`` over ``nv`` velocities (made once
    per shape, then looked up by the parts' keys)."""
    layouts = _layouts_of(nv, constraints)
    key = tuple([task.key for task in tasks])
    layout = layouts.get(key)
    if layout is None:
        layout = layouts[key] = _layout(nv, tasks, constraints)
    return layout


def build_qp(kinematics: Kinematics, tasks: Sequence, constraints: Sequence) -> BalanceQP:
    """The QP of ``tasks`` and ``constraints`` (:mod:`imitate_eval.balance_tasks`) at the
    snapshot ``kinematics``: each part computes its rows, and they are stacked in the order
    given (equality rows, then the task outputs' definitions; inequality rows; bounds)."""
    nv = kinematics.jacobians.shape[1]
    layout = qp_layout(nv, tasks, constraints)
    size = layout.size
    linear = np.zeros(size)
    outputs = []
    start = nv
    for task in tasks:
        if task.form == "coordinate_task":
            target = task.target
            if target is not None:
                # The compiled pass writes by index, unchecked.
                if target.shape != (task.stop - task.start,):
                    raise ValueError(f"task {task.name}: target of shape {target.shape} for "
                                     f"coordinates {task.start}..{task.stop - 1}")
                qp_kernels.scaled_into(linear, task.start, target, -task.weight)
        elif task.weight > 0.0:
            jacobian, target = task.rows(kinematics)
            if jacobian.shape != (target.shape[0], nv) or start + target.shape[0] > size:
                raise ValueError(f"task {task.name}: rows {jacobian.shape} and target "
                                 f"{target.shape} do not fit its layout")
            qp_kernels.scaled_into(linear, start, target, -task.weight)
            start += target.shape[0]
            outputs.append(jacobian)
    p = len(layout.labels_ineq)
    ineq_rows, ineq_rhs = np.empty((p, nv)), np.empty(p)
    equalities, bounds, row = [], None, 0
    for constraint in constraints:
        form = constraint.form
        if form == "equality":
            equalities.append(constraint.rows(kinematics))
        elif form == "inequality":
            stop = row + layout.inequality_rows[row]
            constraint.fill(kinematics, ineq_rows[row:stop], ineq_rhs[row:stop])
            row = stop
        elif bounds is None:
            bounds = constraint.bounds(kinematics)
        else:
            more = constraint.bounds(kinematics)
            bounds = (np.maximum(bounds[0], more[0]), np.minimum(bounds[1], more[1]))
    if bounds is None:
        bounds = (np.full(nv, -np.inf), np.full(nv, np.inf))
    k = size - nv
    if k:
        # The outputs' definitions J v - y = 0 below the equality rows.
        n_eq = sum(rows.shape[0] for rows, _ in equalities)
        eq_rows = np.zeros((n_eq + k, size))
        eq_rhs = np.zeros(n_eq + k)
        if equalities:
            eq_rows[:n_eq, :nv], eq_rhs[:n_eq] = _stack(equalities, nv, nv)
        eq_rows[n_eq:, :nv] = np.vstack(outputs)
        eq_rows[n_eq:, nv:] = -np.eye(k)
        unbounded = np.full(k, np.inf)
        lower = np.concatenate([bounds[0], -unbounded])
        upper = np.concatenate([bounds[1], unbounded])
    else:
        eq_rows, eq_rhs = (_stack(equalities, size, nv) if equalities
                           else (np.zeros((0, size)), _NO_ROWS_RHS))
        lower, upper = bounds
    if k:
        padded = np.zeros((p, size))
        padded[:, :nv] = ineq_rows
        ineq_rows = padded
    return BalanceQP(layout, linear, eq_rows, eq_rhs, ineq_rows, ineq_rhs, lower, upper)


def qp_from_arrays(weights: np.ndarray, linear: np.ndarray, *, eq_rows=None, eq_rhs=None,
                   ineq_rows=None, ineq_rhs=None, lower=None, upper=None,
                   labels_eq: tuple[str, ...] = (), labels_ineq: tuple[str, ...] = ()
                   ) -> BalanceQP:
    """A :class:`BalanceQP` written by hand (no task outputs: z = v); missing rows are none and
    missing bounds infinite. For small reference problems."""
    weights = np.array(weights, dtype=float)
    n = weights.shape[0]
    eq_rows = np.zeros((0, n)) if eq_rows is None else np.array(eq_rows, dtype=float)
    ineq_rows = np.zeros((0, n)) if ineq_rows is None else np.array(ineq_rows, dtype=float)
    eq_rhs = np.zeros(len(eq_rows)) if eq_rhs is None else np.array(eq_rhs, dtype=float)
    ineq_rhs = np.zeros(len(ineq_rows)) if ineq_rhs is None else np.array(ineq_rhs, dtype=float)
    lower = np.full(n, -np.inf) if lower is None else np.array(lower, dtype=float)
    upper = np.full(n, np.inf) if upper is None else np.array(upper, dtype=float)
    labels_eq = labels_eq or tuple(f"eq{i}" for i in range(len(eq_rows)))
    labels_ineq = labels_ineq or tuple(f"ineq{i}" for i in range(len(ineq_rows)))
    weights.flags.writeable = False
    inverse = None
    if (weights > 0.0).all():
        inverse = 1.0 / weights
        inverse.flags.writeable = False
    names = tuple(f"z{i}" for i in range(n))
    upper_names = tuple(f"max:{c}" if np.isfinite(u) else ""
                        for c, u in zip(names, upper, strict=True))
    lower_names = tuple(f"min:{c}" if np.isfinite(lo) else ""
                        for c, lo in zip(names, lower, strict=True))
    layout = QPLayout(n, n, weights, inverse, tuple(labels_eq), tuple(labels_ineq), upper_names,
                      lower_names, names, 0, {0: len(labels_ineq)} if labels_ineq else {})
    return BalanceQP(layout, np.array(linear, dtype=float), eq_rows, eq_rhs, ineq_rows,
                     ineq_rhs, lower, upper)


# ------------------------------------------------------------------------------ solving

#: Solver paths of a :class:`BalanceStep`, from the cheapest. ``closed_form``: no inequality is
#: active at the optimum; ``clipped``: only bounds of coordinates that no equality or active
#: row involves (the problem separates: the closed form plus clipping); ``active_set``: rows or
#: bounds that couple coordinates are active (the structured dual active set); ``cold_restart``:
#: the same solver, after its warm start from the previous step did not settle, from zero
#: multipliers; ``clarabel``: Clarabel (interior point), its answer polished by the structured
#: solver where it can be.
PATHS = ("closed_form", "clipped", "active_set", "cold_restart", "clarabel")


class BalanceStep(NamedTuple):
    """One solved step.

    Attributes:
        v: ``(nv,)`` the generalised velocity.
        status: one of :data:`PATHS`.
        clarabel_status: Clarabel's status (``"Solved"`` or a certified ``"AlmostSolved"``)
            where Clarabel was used, else "".
        qp: the problem solved (names the active rows).
        z: ``(size,)`` the whole solution, v and the task outputs.
        y: ``(size,)`` for a structured answer the Lagrangian's unclipped minimiser (a
            coordinate with ``z != y`` sits on a bound), else None.
        multipliers: the structured solver's multipliers, of the equality rows then of the
            ``working_rows`` (indices of inequality rows); passed back as ``previous`` they seed
            the next step. None for a raw Clarabel answer.
        solves: Schur systems solved by the structured solver (0 for a raw Clarabel answer).
    """

    v: np.ndarray
    status: str
    clarabel_status: str
    qp: BalanceQP
    z: np.ndarray
    y: np.ndarray | None = None
    multipliers: np.ndarray | None = None
    working_rows: np.ndarray | None = None
    solves: int = 0

    @property
    def used_clarabel(self) -> bool:
        return self.status == "clarabel"

    @property
    def active(self) -> tuple[str, ...]:
        """Names of the bounds and inequality rows tight at the answer."""
        qp, z = self.qp, self.z
        layout = qp.layout
        if self.y is not None:
            clipped = np.flatnonzero(z != self.y)
            names = [layout.labels_upper[i] if self.y[i] > z[i] else layout.labels_lower[i]
                     for i in clipped.tolist()]
            rows = [] if self.working_rows is None else self.working_rows.tolist()
            return tuple(names) + tuple(layout.labels_ineq[i] for i in rows)
        tol = 1e-7
        names = [layout.labels_upper[i] for i in np.flatnonzero(z >= qp.upper - tol)]
        names += [layout.labels_lower[i] for i in np.flatnonzero(z <= qp.lower + tol)]
        rows = np.flatnonzero(qp.ineq_rows @ z >= qp.ineq_rhs - tol)
        return tuple(names) + tuple(layout.labels_ineq[i] for i in rows)

    @property
    def dual(self) -> np.ndarray | None:
        """``(n_eq + n_ineq,)`` multipliers of the structured solver (0 for the inequality rows
        not in the working set), or None."""
        if self.multipliers is None:
            return None
        n_eq = self.qp.eq_rows.shape[0]
        dual = np.zeros(n_eq + self.qp.ineq_rows.shape[0])
        dual[:n_eq] = self.multipliers[:n_eq]
        dual[n_eq + self.working_rows] = self.multipliers[n_eq:]
        return dual


_DUAL_STATUS = {qp_kernels.DUAL_CLOSED_FORM: "closed_form", qp_kernels.DUAL_CLIPPED: "clipped",
                qp_kernels.DUAL_ACTIVE_SET: "active_set"}
_NO_WORKING = np.zeros(0, dtype=np.int64)


def _solve_structured(qp: BalanceQP, lam: np.ndarray, working: np.ndarray,
                      status: str | None = None, clarabel_status: str = "",
                      max_solves: int | None = None) -> BalanceStep | None:
    """The QP's minimiser by the structured dual active set from multipliers ``lam`` (of the
    equality rows, then of the ``working`` inequality rows), with its optimality certificate;
    None if the iterations do not settle within ``max_solves`` (default DUAL_MAX_SOLVES) Newton
    steps.

    The cost is diagonal in z and the bounds are separable, so for any multipliers ``lam`` of
    the equality rows and of a working set W of inequality rows (``K = [eq_rows;
    ineq_rows[W]]``, right-hand side r) the Lagrangian's minimiser over the box is explicit::

        y(lam) = -(linear + K' lam) / weights,        z(lam) = clip(y(lam), lower, upper).

    Coordinates in no row of K (the arms and head while no COM row is active: the contact rows
    do not involve them) have ``(K' lam)_j = 0``: they get their clipped target velocity, which
    is the exact solution of their own box problem, the QP separating into that box and the
    rest. ``z(lam)`` minimises the Lagrangian over the box, so z is the QP's minimiser as soon
    as ``K z = r`` (within EQUALITY_TOL), the multipliers of W are >= 0 and every other
    inequality row holds: these are the KKT conditions, with bound multipliers ``weights * |y -
    z|`` >= 0 by construction. That is the certificate checked before returning.

    ``lam`` maximises the concave dual ``phi(lam) = min_box L(z, lam)``, whose gradient is
    ``K z(lam) - r``, by Newton's method: the generalised Hessian is ``-K diag(free / weights)
    K'`` (free: coordinates not clipped), so a Newton step is one Schur-complement solve, the
    closed form of the equality-constrained problem with the clipped coordinates held at their
    bounds. A step that overshoots the dual's maximum along its direction (a coordinate jumping
    from one bound to the other) is cut back by an exact line search. W changes as in an active
    set method: rows with a negative multiplier leave, violated rows enter. The iterations run
    compiled (:func:`imitate_eval.qp_kernels.dual_solve`); this function prepares and reads them.
    """
    layout, eq_rows, ineq_rows = qp.layout, qp.eq_rows, qp.ineq_rows
    n_eq, size = eq_rows.shape
    p = ineq_rows.shape[0]
    # The compiled solver reads these by index, unchecked.
    if (size != layout.size or qp.eq_rhs.shape[0] != n_eq or ineq_rows.shape[1] != size
            or qp.ineq_rhs.shape[0] != p or qp.lower.shape[0] != size
            or qp.upper.shape[0] != size or qp.linear.shape[0] != size
            or lam.shape[0] != n_eq + working.shape[0] or qp.lower.ndim + qp.upper.ndim
            + qp.linear.ndim + qp.eq_rhs.ndim + qp.ineq_rhs.ndim + lam.ndim != 6):
        raise ValueError("BalanceQP: the shapes of its rows, bounds and cost do not fit")
    z, y = np.empty(size), np.empty(size)
    lam_out, working_out = np.empty(n_eq + p), np.empty(p, dtype=np.int64)
    # The residual tolerance is relative to the size of the targets: the rows are O(1) (m/s or
    # rad/s per unit of z, dt-scaled for the COM rows), so this bounds the residual at
    # EQUALITY_TOL of the velocities' scale.
    code, n_working, solves = qp_kernels.dual_solve(
        eq_rows, qp.eq_rhs, ineq_rows, qp.ineq_rhs, layout.inverse_weights, qp.lower,
        qp.upper, qp.linear, lam, working, EQUALITY_TOL,
        DUAL_MAX_SOLVES if max_solves is None else max_solves, FEASIBILITY_TOL, MULTIPLIER_TOL,
        z, y, lam_out, working_out)
    if code == qp_kernels.DUAL_FAILED:
        return None
    return structured_step(qp, code, z, y, lam_out, working_out, n_working, solves, status,
                           clarabel_status)


def structured_step(qp: BalanceQP, code: int, z: np.ndarray, y: np.ndarray, lam: np.ndarray,
                    working: np.ndarray, n_working: int, solves: int, status: str | None = None,
                    clarabel_status: str = "") -> BalanceStep:
    """The :class:`BalanceStep` of a certified :func:`~imitate_eval.qp_kernels.dual_solve`
    answer (its code, outputs and counts; ``status`` by default the path its code names)."""
    n_eq = qp.eq_rows.shape[0]
    return BalanceStep(z[:qp.layout.nv], status or _DUAL_STATUS[code], clarabel_status, qp, z,
                       y, lam[:n_eq + n_working], working[:n_working], solves)


def _warm_start(qp: BalanceQP, previous: BalanceStep | None):
    """The previous step's multipliers and working set, where they fit this QP's rows."""
    return warm_start_of(qp.eq_rows.shape[0], qp.ineq_rows.shape[0], previous)


def warm_start_of(n_eq: int, p: int, previous: BalanceStep | None):
    """The previous step's multipliers and working set, where they fit a QP of ``n_eq``
    equality and ``p`` inequality rows; None where they do not (or there are none)."""
    if previous is None or previous.multipliers is None:
        return None
    if (previous.qp.ineq_rows.shape[0] != p
            or previous.multipliers.shape[0] != n_eq + previous.working_rows.shape[0]):
        return None
    return previous.multipliers, previous.working_rows


def solve_qp(qp: BalanceQP, *, frame: int, time_s: float, previous: BalanceStep | None = None,
             method: str = "auto") -> BalanceStep:
    """Solve ``qp``; ``frame`` and ``time_s`` only label a failure.

    Paths, first to last (see :data:`PATHS`):

    1. The structured dual active set of :func:`_solve_structured` (every weight positive),
       warm-started from the ``previous`` step's multipliers where they fit (DUAL_MAX_SOLVES
       Newton steps); if it does not settle, again from zero multipliers (``cold_restart``,
       RESTART_MAX_SOLVES); without a warm start, from zero directly.
    2. Clarabel on the same problem. Its answer is then polished by the structured solver
       started from Clarabel's multipliers (exact optimum, certified as in 1); where the
       polish does not settle Clarabel's own answer is kept. A status other than ``Solved``
       or ``AlmostSolved`` raises :class:`~imitate_eval.errors.SolverError` naming the frame,
       the time, the status and the most violated row; ``AlmostSolved`` is accepted only if
       its KKT residual is within ALMOST_SOLVED_KKT_TOL (certified), else the same error.

    ``method="clarabel"``: Clarabel alone, unpolished (an independent reference for tests).
    """
    if method not in ("auto", "clarabel"):
        raise ValueError(f"method must be 'auto' or 'clarabel', got {method!r}")
    structured = qp.layout.inverse_weights is not None
    if method == "auto" and structured:
        start = _warm_start(qp, previous)
        if start is not None:
            step = _solve_structured(qp, *start)
            if step is not None:
                return step
        step = _solve_structured(qp, np.zeros(qp.eq_rows.shape[0]), _NO_WORKING,
                                 None if start is None else "cold_restart", "",
                                 RESTART_MAX_SOLVES)
        if step is not None:
            return step
    z, status, eq_duals, ineq_duals = _clarabel_solution(qp, frame=frame, time_s=time_s)
    if method == "auto" and structured:
        # The rows Clarabel found active: their multiplier exceeds their slack (an interior
        # point's inactive rows keep a slack far above their multiplier, and the reverse).
        slack = qp.ineq_rhs - qp.ineq_rows @ z
        working = np.flatnonzero(ineq_duals > slack).astype(np.int64)
        polished = _solve_structured(qp, np.concatenate([eq_duals, ineq_duals[working]]),
                                     working, "clarabel", status, POLISH_MAX_SOLVES)
        if polished is not None:
            return polished
    return BalanceStep(z[:qp.layout.nv], "clarabel", status, qp, z)


def _csc(dense: np.ndarray):
    """``dense`` as a scipy CSC matrix, built from its non-zeros directly (scipy's own
    conversions cost milliseconds on these small matrices)."""
    from scipy import sparse

    columns, rows = np.nonzero(dense.T)
    indptr = np.zeros(dense.shape[1] + 1, dtype=np.int64)
    np.cumsum(np.bincount(columns, minlength=dense.shape[1]), out=indptr[1:])
    return sparse.csc_matrix((dense.T[columns, rows], rows, indptr), shape=dense.shape)


def _clarabel_problem(qp: BalanceQP):
    """``(P, q, A, b, cones, upper, lower)`` of Clarabel for ``qp``: the equality rows (zero
    cone), then the inequality rows, the finite upper bounds and the finite lower bounds
    (non-negative cone); ``upper``, ``lower`` the coordinates of those bounds."""
    import clarabel
    from scipy import sparse

    size = qp.layout.size
    upper = np.flatnonzero(np.isfinite(qp.upper))
    lower = np.flatnonzero(np.isfinite(qp.lower))
    n_eq, p = qp.eq_rows.shape[0], qp.ineq_rows.shape[0]
    dense = np.zeros((n_eq + p + len(upper) + len(lower), size))
    dense[:n_eq] = qp.eq_rows
    dense[n_eq:n_eq + p] = qp.ineq_rows
    start = n_eq + p
    dense[start + np.arange(len(upper)), upper] = 1.0
    dense[start + len(upper) + np.arange(len(lower)), lower] = -1.0
    b = np.concatenate([qp.eq_rhs, qp.ineq_rhs, qp.upper[upper], -qp.lower[lower]])
    cones = []
    if n_eq:
        cones.append(clarabel.ZeroConeT(n_eq))
    if len(b) - n_eq:
        cones.append(clarabel.NonnegativeConeT(len(b) - n_eq))
    diagonal = np.arange(size)
    P = sparse.csc_matrix((np.asarray(qp.layout.weights, dtype=float), diagonal,
                           np.arange(size + 1)), shape=(size, size))
    return P, np.asarray(qp.linear, dtype=float), _csc(dense), b, cones, upper, lower


def _run_clarabel(P, q, A, b, cones):
    """Clarabel's solution object (tolerances 1e-10; the answer is integrated 50 times a
    second)."""
    import clarabel

    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = 1e-10
    return clarabel.DefaultSolver(P, q, A, b, cones, settings).solve()


def _clarabel_solution(qp: BalanceQP, *, frame: int, time_s: float):
    """``(z, status, equality multipliers, inequality-row multipliers)`` from Clarabel, or a
    :class:`SolverError`."""
    P, q, A, b, cones, upper, lower = _clarabel_problem(qp)
    try:
        solution = _run_clarabel(P, q, A, b, cones)
    except Exception as exc:  # a malformed problem inside the Rust solver
        raise SolverError(f"Clarabel raised {type(exc).__name__}: {exc}", frame=frame,
                          time_s=time_s, status="exception") from exc
    status = str(solution.status).rsplit(".", 1)[-1]
    z = np.asarray(solution.x, dtype=float)
    duals = np.asarray(solution.z, dtype=float)
    if status not in ("Solved", "AlmostSolved") or not np.all(np.isfinite(z)) \
            or z.shape != (qp.layout.size,) or duals.shape != b.shape:
        raise SolverError(_describe_violation(qp, z), frame=frame, time_s=time_s,
                          status=status)
    if status == "AlmostSolved":
        residual = kkt_residual(qp, z, duals)
        if not residual <= ALMOST_SOLVED_KKT_TOL:
            raise SolverError(f"KKT residual {residual:.3g} above {ALMOST_SOLVED_KKT_TOL:g}, "
                              f"not certified; {_describe_violation(qp, z)}", frame=frame,
                              time_s=time_s, status=status)
    n_eq, p = qp.eq_rows.shape[0], qp.ineq_rows.shape[0]
    return z, status, duals[:n_eq], duals[n_eq:n_eq + p]


def kkt_residual(qp: BalanceQP, z: np.ndarray, duals: np.ndarray) -> float:
    """The largest violation of the KKT conditions at ``z`` with Clarabel's multipliers
    ``duals`` (rows as in :func:`_clarabel_problem`), relative to the problem's scale:
    stationarity ``W z + linear + A' duals = 0``, primal feasibility, the inequality
    multipliers >= 0 and complementary slackness. For a convex QP these are sufficient: a small
    residual certifies a nearly optimal answer."""
    _, _, A, b, _, _, _ = _clarabel_problem(qp)
    n_eq = qp.eq_rows.shape[0]
    residual_rows = A @ z - b
    stationarity = qp.layout.weights * z + qp.linear + A.T @ duals
    scale = 1.0 + max(float(np.abs(qp.linear).max(initial=0.0)),
                      float(np.abs(b).max(initial=0.0)), float(np.abs(z).max(initial=0.0)))
    dual_scale = 1.0 + float(np.abs(duals).max(initial=0.0))
    violations = [
        float(np.abs(stationarity).max(initial=0.0)) / (scale * dual_scale),
        float(np.abs(residual_rows[:n_eq]).max(initial=0.0)) / scale,
        float(np.maximum(residual_rows[n_eq:], 0.0).max(initial=0.0)) / scale,
        float(np.maximum(-duals[n_eq:], 0.0).max(initial=0.0)) / dual_scale,
        float(np.abs(duals[n_eq:] * residual_rows[n_eq:]).max(initial=0.0)) / (scale
                                                                               * dual_scale),
    ]
    return max(violations) if np.all(np.isfinite(violations)) else float("inf")


def _describe_violation(qp: BalanceQP, z: np.ndarray) -> str:
    """Name the constraint the solver's last iterate violates most (a hint for the user)."""
    n_eq, n_ineq = qp.eq_rows.shape[0], qp.ineq_rows.shape[0]
    where = f"{n_eq} equalities, {n_ineq} inequalities"
    if z.shape != qp.linear.shape or not np.all(np.isfinite(z)):
        return where
    layout = qp.layout
    with np.errstate(invalid="ignore"):
        violations = np.concatenate([np.abs(qp.eq_rows @ z - qp.eq_rhs),
                                     qp.ineq_rows @ z - qp.ineq_rhs, z - qp.upper,
                                     qp.lower - z])
    labels = (layout.labels_eq + layout.labels_ineq + layout.labels_upper
              + layout.labels_lower)
    violations = np.where(np.isfinite(violations), violations, -np.inf)
    if not len(violations):
        return where
    worst = int(np.argmax(violations))
    return f"{where}; most violated: {labels[worst] or 'a bound'} by {violations[worst]:.3g}"


def least_norm_solution(A: np.ndarray, b: np.ndarray, inverse_weights: np.ndarray,
                        b_max: float | None = None) -> np.ndarray | None:
    """Minimiser ``(n,)`` of ``1/2 sum_i x_i^2 / inverse_weights_i`` subject to ``A x = b``
    (the contact projection's Gauss-Newton steps).

    ``x = W A' (A W A')^-1 b`` with ``W = diag(inverse_weights)`` (a zero entry holds that
    coordinate at zero), one step of iterative refinement if the residual is above
    EQUALITY_TOL; None if ``A x = b`` cannot be met. ``b_max``: ``max |b|`` if already known.
    """
    A = np.ascontiguousarray(A, dtype=float)
    b = np.ascontiguousarray(b, dtype=float)
    inverse_weights = np.ascontiguousarray(inverse_weights, dtype=float)
    if A.ndim != 2 or b.shape != (A.shape[0],) or inverse_weights.shape != (A.shape[1],):
        raise ValueError(f"least_norm_solution: A {A.shape}, b {b.shape} and inverse_weights "
                         f"{inverse_weights.shape} do not fit")
    b_max = float(abs(b).max()) if b_max is None else b_max
    x = np.empty(A.shape[1])
    found = qp_kernels.least_norm_solution(A, b, inverse_weights, EQUALITY_TOL * (1.0 + b_max),
                                           x)
    return x if found else None
