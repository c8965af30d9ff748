"""The velocity-level balance QP of paper section 5 (eqs. 34-41): build it, then solve it.

At every balancer period ``dt`` the robot's generalised velocity ``v`` (floating base first, then
the actuated joints, ``nv = 6 + n_joints``) is the solution of

    min  1/2 ||v_j - v_target||^2 + 1/2 w_b ||v_base||^2 (+ optional COM / swing-foot tasks)  (34)
    s.t. J_sole v = 0 for every sole in contact (flat and fixed)                              (35)
         n_i . (c_xy + J_xy v dt) <= b_i - d_s for every support-polygon edge i                (36)
         joint position limits after one period and velocity limits                          (36)

The COM rows are a one-step-ahead form of eqs. (40)-(41): while the COM projection lies further
than ``d_s`` inside edge i, it may move outwards but not beyond the line ``d_s`` inside that edge
within one period; once it is in the band ``[b_i - d_s, b_i]`` (right-hand side clipped at 0),
the row reads ``n_i . J_xy v <= 0``: exactly eqs. (40)-(41), "do not move further out". The
clipping also keeps ``v = 0`` feasible (inside the joint limits), so the QP never becomes
infeasible merely because the COM started outside the margin.

:func:`build_qp` returns the plain matrices (testable without any solver) and the same problem
in a structured form (:class:`QPStructure`: diagonal cost, the joint box as bounds);
:func:`solve_qp` solves it by a dual active set on that structure (Newton steps that are the
closed form of the equality-constrained problem with the clipped coordinates held; the arms
and head, in no contact row, separate and are clipped), else by the generic closed-form active
set on the plain matrices, else with Clarabel; every answer is checked against the KKT
conditions. The support polygon is general (any convex polygon, edges in any direction: after a
walk's turn the feet are no longer aligned with the world axes); for one foot it is the paper's
rectangle.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.linalg.lapack import dposv, dpotrf, dpotrs

from . import qp_kernels
from .errors import SolverError

#: Names of the six rows of a sole's velocity constraint (world-aligned linear, then angular).
TWIST_AXES = ("vx", "vy", "vz", "wx", "wy", "wz")

#: Inequality slack tolerated by the closed-form fast path (rad/s- or m-scaled rows).
FEASIBILITY_TOL = 1e-10

#: Relative residual of ``A_eq v = b_eq`` above which the closed form is not trusted.
EQUALITY_TOL = 1e-9

#: Most negative multiplier of a tight inequality still accepted as >= 0 (KKT check).
MULTIPLIER_TOL = 1e-9

#: A joint beyond its limit by less than this (rad) counts as at the limit.
JOINT_LIMIT_TOL_RAD = 1e-6

#: Closed-form active-set iterations tried before Clarabel (warm start, then primal).
WARM_START_MAX_ITER = 4
ACTIVE_SET_MAX_ITER = 60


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


@dataclass(frozen=True)
class SwingTask:
    """Desired world-aligned twist ``(6,)`` [m/s linear, rad/s angular] of a swinging sole."""

    side: str
    twist_world: np.ndarray


@dataclass
class QPStructure:
    """The balance QP in the form its structured solver uses (built by :class:`QPBuilder`).

    Variables ``z = (v, y)``: the generalised velocity ``v`` ``(nv,)`` and one output ``y`` per
    row of the cost's tasks (COM shift, swing sole: ``y = J_task v``, ``k`` rows in all), so
    that the cost is diagonal in z::

        min  1/2 sum_i weights_i z_i^2 + linear' z
        s.t. eq_rows z = eq_rhs            (contacts (35), then y - J_task v = 0 written as
                                            J_task v - y = 0)
             ineq_rows z <= ineq_rhs       (ground rows, then the COM rows (36), (40)-(41))
             lower <= z <= upper           (the joint box (36); +-inf for the base and y)

    On ``y = J_task v`` a task's ``w/2 |J_task v - t|^2`` is ``w/2 |y|^2 - w t'y`` plus a
    constant, so the minimiser in v is that of the :class:`BalanceQP` it came from. Shapes: ``n =
    nv + k``; ``eq_rows`` ``(n_eq + k, n)``; ``ineq_rows`` ``(p, n)``, which are the rows
    ``G[n_box:]`` of the BalanceQP; ``upper_row`` / ``lower_row`` ``(n,)`` name the BalanceQP's G
    row of each coordinate's bound (-1: none). ``unconstrained`` ``(n,)`` is the cost's own
    minimiser ``-linear / weights`` (the target velocities, 0 for the base).
    """

    weights: np.ndarray
    inverse_weights: np.ndarray
    linear: np.ndarray
    unconstrained: np.ndarray
    eq_rows: np.ndarray
    eq_rhs: np.ndarray
    ineq_rows: np.ndarray
    ineq_rhs: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    upper_row: np.ndarray
    lower_row: np.ndarray
    n_box: int


@dataclass
class BalanceQP:
    """``min 1/2 x'Px + q'x  s.t.  A_eq x = b_eq,  G x <= h`` with ``x = v`` in R^nv.

    ``v`` is the robot's generalised velocity (floating base in Pinocchio's convention, then the
    joints in ``robot.joint_names`` order, rad/s). ``labels_eq`` / ``labels_ineq`` name each row.
    ``inverse_diagonal`` ``(nv,)`` is ``1 / diag(P)`` when P is diagonal (and positive), else
    None: the closed form then needs no factorisation. ``structure``: the same problem in the
    form of :class:`QPStructure` (None for a QP built by hand: then only the generic solvers
    apply). Not frozen: a frozen dataclass's constructor costs five times as much, and the
    builder makes one every 20 ms (the arrays are buffers anyway, see :class:`QPBuilder`).
    """

    P: np.ndarray
    q: np.ndarray
    A_eq: np.ndarray
    b_eq: np.ndarray
    G: np.ndarray
    h: np.ndarray
    labels_eq: tuple[str, ...]
    labels_ineq: tuple[str, ...]
    inverse_diagonal: np.ndarray | None = None
    structure: QPStructure | None = None


#: Solver paths of a :class:`BalanceStep`, from the cheapest. ``closed_form``: no inequality is
#: active at the optimum; ``clipped``: only box rows of coordinates that no equality or active
#: row involves (the problem separates: the closed form plus clipping); ``active_set``: rows that
#: couple coordinates are active (structured dual active set); ``primal_active_set``: the
#: generic closed-form active-set search; otherwise Clarabel's own status.
PATHS = ("closed_form", "clipped", "active_set", "primal_active_set", "clarabel")


@dataclass
class BalanceStep:
    """One solved step: ``v`` ``(nv,)``, whether Clarabel was needed, and the solver status
    (one of :data:`PATHS` but ``"clarabel"``, or Clarabel's own status). ``active_rows`` index
    the inequality rows of the QP that are tight at ``v`` and ``active`` names them (both
    worked out when first read). The structured solver also leaves its multipliers: of the
    equality rows, then of the ``working`` general inequality rows (indices into the
    structure's ``ineq_rows``, of which there are ``n_general``); passed back as ``previous``
    they seed the next step (``working_rows``: the same indices as an int64 array, as the
    compiled solver takes them). ``solves``: Schur systems solved (0 for Clarabel)."""

    v: np.ndarray
    used_clarabel: bool
    status: str
    rows: tuple[int, ...] | Callable[[], np.ndarray] = ()
    labels: tuple[str, ...] = ()
    multipliers: np.ndarray | None = None
    working: tuple[int, ...] = ()
    n_general: int = 0
    solves: int = 0
    working_rows: np.ndarray | None = None

    @property
    def active_rows(self) -> np.ndarray:
        """Indices ``(k,)`` of the tight inequality rows."""
        rows = self.rows
        return np.asarray(rows() if callable(rows) else rows, dtype=np.intp)

    @property
    def active(self) -> tuple[str, ...]:
        """Labels of the tight inequality rows."""
        labels = self.labels
        return tuple(labels[i] for i in self.active_rows.tolist())

    @property
    def dual(self) -> np.ndarray | None:
        """``(n_eq + n_general,)`` multipliers of the structured solver (0 for the general rows
        not in the working set), or None."""
        if self.multipliers is None:
            return None
        n_eq = len(self.multipliers) - len(self.working)
        dual = np.zeros(n_eq + self.n_general)
        dual[:n_eq] = self.multipliers[:n_eq]
        dual[n_eq + np.asarray(self.working, dtype=np.intp)] = self.multipliers[n_eq:]
        return dual


def _balance_section(config):
    return getattr(config, "balance", config)


class _Layout:
    """Views into the builder's buffers and the row labels for one contact set and polygon
    size (the rows' places do not change from step to step)."""

    __slots__ = ("contacts", "n_edges", "frames", "swinging", "n_eq", "n_rows", "jacobians", "A_eq",
                 "com_jacobian", "b_eq", "G", "h", "G_com", "h_com", "G_general", "h_general",
                 "labels_eq", "labels_ineq")


class QPBuilder:
    """Builds the balance QP of one robot, reusing preallocated buffers between steps.

    The arrays of a returned :class:`BalanceQP` (and of its structure) are views of those
    buffers: the next :meth:`build` overwrites them (copy what must outlive a step).
    :func:`build_qp` is the pure form, with fresh buffers at every call.

    Row order of the inequalities: the joint box (``joint_max:*`` then ``joint_min:*``), the
    ground rows of the swinging soles (``ground:*``), then the COM rows (``com:edge*``).
    """

    #: Largest support polygon handled (edges).
    MAX_EDGES = 16

    def __init__(self, robot, config) -> None:
        cfg = _balance_section(config)
        self.robot, self.cfg = robot, cfg
        self.dt = float(cfg.dt_s)
        names = tuple(robot.joint_names)
        n = len(names)
        nv = 6 + n
        self.n_joints, self.nv = n, nv
        self.lower = np.asarray(robot.lower_rad, dtype=float)
        self.upper = np.asarray(robot.upper_rad, dtype=float)
        self.vmax = np.asarray(robot.velocity_limit_rad_s, dtype=float)
        # The contact projection may leave a joint a hair beyond its limit; such a joint counts
        # as at the limit, so that v = 0 stays feasible. Box rows: v <= (upper - q)/dt and
        # -v <= (q - lower)/dt, both clipped to [-v_max, v_max].
        self._box_upper = (self.upper + JOINT_LIMIT_TOL_RAD) / self.dt
        self._box_lower = (self.lower - JOINT_LIMIT_TOL_RAD) / self.dt
        self._box_vmax = np.concatenate([self.vmax, self.vmax])
        self._last_layout: _Layout | None = None
        self._edge_distance = np.zeros(self.MAX_EDGES)
        weights = np.ones(nv)
        weights[:6] = cfg.base_weight
        self.P_diagonal = np.diag(weights)
        self.P_diagonal.flags.writeable = False
        self.P_inverse_diagonal = 1.0 / weights if (weights > 0).all() else None
        self._weights = weights
        self._q = np.zeros(nv)
        self._unconstrained = np.zeros(nv)
        self._A = np.zeros((12 + 3, nv))
        self._b = np.zeros(12)
        self._b.flags.writeable = False
        rows = 2 * n + 2 + self.MAX_EDGES
        self._G = np.zeros((rows, nv))
        self._G[np.arange(n), 6 + np.arange(n)] = 1.0
        self._G[n + np.arange(n), 6 + np.arange(n)] = -1.0
        # h with six +inf in front: ``bounds[:nv]`` is then the upper bound of v (the base is
        # unbounded, the joints' upper bounds are h's first n rows) without a copy.
        self._bounds = np.zeros(6 + rows)
        self._bounds[:6] = np.inf
        self._h = self._bounds[6:]
        self._v_upper = self._bounds[:nv]
        self._v_lower = np.full(nv, -np.inf)
        self._sole_jacobian = np.zeros((6, nv))
        self._upper_row = np.full(nv, -1, dtype=np.intp)
        self._lower_row = np.full(nv, -1, dtype=np.intp)
        self._upper_row[6:] = np.arange(n)
        self._lower_row[6:] = n + np.arange(n)
        self._box_labels = (tuple(f"joint_max:{name}" for name in names)
                            + tuple(f"joint_min:{name}" for name in names))
        self._layouts: dict[tuple, _Layout] = {}

    def _layout(self, contacts: tuple[str, ...], n_edges: int) -> _Layout:
        key = (contacts, n_edges)
        layout = self._layouts.get(key)
        if layout is not None:
            return layout
        if n_edges > self.MAX_EDGES:
            raise ValueError(f"support polygon has {n_edges} edges, at most {self.MAX_EDGES} "
                             f"handled")
        n = self.n_joints
        layout = _Layout()
        layout.contacts, layout.n_edges = contacts, n_edges
        layout.frames = tuple(self.robot.sole_frames[side] for side in contacts)
        layout.swinging = tuple(side for side in ("left", "right") if side not in contacts)
        layout.n_eq = n_eq = 6 * len(contacts)
        start = 2 * n + len(layout.swinging)
        layout.n_rows = n_rows = start + n_edges
        # The contact rows and the COM Jacobian in one buffer: one call reads and folds both.
        layout.jacobians = self._A[:n_eq + 3]
        layout.A_eq, layout.com_jacobian = self._A[:n_eq], self._A[n_eq:n_eq + 3]
        layout.b_eq = self._b[:n_eq]
        layout.G, layout.h = self._G[:n_rows], self._h[:n_rows]
        layout.G_com, layout.h_com = self._G[start:n_rows], self._h[start:n_rows]
        layout.G_general, layout.h_general = self._G[2 * n:n_rows], self._h[2 * n:n_rows]
        layout.labels_eq = tuple(f"contact:{side}:{axis}" for side in contacts
                                 for axis in TWIST_AXES)
        layout.labels_ineq = (self._box_labels
                              + tuple(f"ground:{side}" for side in layout.swinging)
                              + tuple(f"com:edge{i}" for i in range(n_edges)))
        self._layouts[key] = layout
        return layout

    def build(self, q_state: np.ndarray, target_velocity: np.ndarray,
              contacts: tuple[str, ...], polygon: SupportPolygon, *,
              com_target: np.ndarray | None = None, swing: SwingTask | None = None,
              kinematics_current: bool = False) -> BalanceQP:
        """The QP at ``q_state``; arguments as for :func:`build_qp`."""
        robot, cfg, dt, n = self.robot, self.cfg, self.dt, self.n_joints
        # The compiled pass below reads these by index, unchecked.
        if target_velocity.shape != (n,) or q_state.shape != (robot.nq,):
            raise ValueError(f"target velocity must have shape ({n},) and the configuration "
                             f"({robot.nq},), got {target_velocity.shape} and {q_state.shape}")
        if not kinematics_current:
            robot.update(q_state)
        layout = self._last_layout
        if layout is None or layout.contacts != contacts or layout.n_edges != len(
                polygon.offsets_m):
            layout = self._last_layout = self._layout(tuple(contacts), len(polygon.offsets_m))
        com_m = robot.com()
        # Equalities (35), each contact sole's 6D velocity is zero, and the COM Jacobian.
        robot.frame_jacobians(layout.frames, out=layout.jacobians, com=True)
        com_jacobian = layout.com_jacobian
        jacobian_xy = com_jacobian[:2]
        #: The COM (3,) m and its Jacobian (3, nv) read for the last build (the Jacobian is a
        #: buffer, overwritten by the next build).
        self.com_m, self.com_jacobian = com_m, com_jacobian

        # Cost (34): 1/2 ||v_j - v_target||^2 + 1/2 w_b ||v_base||^2, diagonal unless a task
        # couples the coordinates. ``tasks``: (J_task, weight, desired J_task v).
        linear = self._q
        # Every number of this step's cost, joint box and COM rows, in one compiled pass (what
        # each means is written out below, where the rows are described).
        h = self._h
        box = h[:2 * n]
        h_com = layout.h_com
        #: (k,) distance of the COM projection inside each edge line (< 0: outside that edge);
        #: a buffer, overwritten by the next build.
        self.com_edge_distance_m = edge_distance = self._edge_distance[:len(polygon.offsets_m)]
        #: The least of them: the COM projection is inside the polygon iff it is >= 0.
        self.com_inside_distance_m = qp_kernels.fill_rows(
            target_velocity, q_state[7:], dt, self._box_upper, self._box_lower, self._box_vmax,
            polygon.normals, polygon.offsets_m, com_m, com_jacobian, cfg.safety_margin_m, linear,
            self._unconstrained, box, layout.G_com, h_com, edge_distance, self._v_lower)
        P, q_cost, tasks = self.P_diagonal, linear, None
        if com_target is not None or swing is not None:
            tasks = []
            if com_target is not None:
                velocity_xy = cfg.feedback_gain_per_s * (np.asarray(com_target, float)
                                                         - com_m[:2])
                speed = float(np.hypot(*velocity_xy))
                if speed > cfg.com_shift_speed_m_s:
                    velocity_xy *= cfg.com_shift_speed_m_s / speed
                tasks.append((jacobian_xy.copy(), cfg.com_task_weight, velocity_xy))
            if swing is not None:
                tasks.append((robot.frame_jacobian(robot.sole_frames[swing.side]),
                              cfg.swing_task_weight, np.asarray(swing.twist_world, float)))
            P, q_cost = P.copy(), linear.copy()
            for jacobian, weight, desired in tasks:
                P += weight * (jacobian.T @ jacobian)
                q_cost -= weight * (jacobian.T @ desired)

        # Inequalities (36). Joint box (filled above): lower <= q + v dt <= upper and |v| <=
        # v_max. A joint already outside its range must head back in (clipped to v_max so the
        # box is never empty: (lower - q)/dt <= (upper - q)/dt always).
        # COM rows (filled above), one-step form of eqs. (40)-(41): n_i . (c + J_xy v dt) <=
        # b_i - d_s, the right-hand side clipped at 0 so that a COM already in the margin band
        # may not move further out (eqs. 40-41 themselves) and v = 0 stays feasible.
        row = 2 * n
        # A swinging sole must not go below the ground within one period (z + dt Jz v >= 0).
        for side in layout.swinging:
            _, position = robot.frame_pose(robot.sole_frames[side])
            jacobian = robot.frame_jacobian(robot.sole_frames[side], out=self._sole_jacobian)
            np.multiply(jacobian[2], -dt, out=self._G[row])
            h[row] = max(float(position[2]), 0.0)
            row += 1
        structure = None
        if self.P_inverse_diagonal is not None:
            # The bounds of v (filled above): the upper ones are a view of h (see __init__).
            structure = (self._plain_structure(linear, layout) if tasks is None
                         else self._task_structure(linear, layout, tasks))
        return BalanceQP(P, q_cost, layout.A_eq, layout.b_eq, layout.G, layout.h,
                         layout.labels_eq, layout.labels_ineq,
                         self.P_inverse_diagonal if tasks is None else None, structure)

    def _plain_structure(self, linear: np.ndarray, layout: _Layout) -> QPStructure:
        """The :class:`QPStructure` of a QP without tasks: z = v, views of the buffers."""
        return QPStructure(self._weights, self.P_inverse_diagonal, linear, self._unconstrained,
                           layout.A_eq, layout.b_eq, layout.G_general, layout.h_general,
                           self._v_lower, self._v_upper, self._upper_row, self._lower_row,
                           2 * self.n_joints)

    def _task_structure(self, linear: np.ndarray, layout: _Layout,
                        tasks: list) -> QPStructure:
        """The :class:`QPStructure` with the task outputs as extra variables (fresh arrays:
        these steps are the rarer ones)."""
        nv, n_eq = self.nv, layout.n_eq
        tasks = [task for task in tasks if task[1] > 0.0]   # a zero weight adds nothing
        if not tasks:
            return self._plain_structure(linear, layout)
        k = sum(len(task[0]) for task in tasks)
        size = nv + k
        weights = np.concatenate([self._weights] + [np.full(len(j), w) for j, w, _ in tasks])
        linear_z = np.concatenate([linear] + [-w * np.asarray(t) for _, w, t in tasks])
        eq_rows = np.zeros((n_eq + k, size))
        eq_rows[:n_eq, :nv] = layout.A_eq
        eq_rows[n_eq:, :nv] = np.vstack([task[0] for task in tasks])
        eq_rows[n_eq:, nv:] = -np.eye(k)
        ineq_rows = np.zeros((len(layout.h_general), size))
        ineq_rows[:, :nv] = layout.G_general
        eq_rhs = np.zeros(n_eq + k)
        eq_rhs.flags.writeable = False    # as the plain structure's (one compiled solver)
        unbounded = np.full(k, np.inf)
        none = np.full(k, -1, dtype=np.intp)
        inverse = 1.0 / weights
        return QPStructure(
            weights, inverse, linear_z, -linear_z * inverse, eq_rows, eq_rhs,
            ineq_rows, layout.h_general, np.concatenate([self._v_lower, -unbounded]),
            np.concatenate([self._v_upper, unbounded]),
            np.concatenate([self._upper_row, none]), np.concatenate([self._lower_row, none]),
            2 * self.n_joints)


def build_qp(robot, q_state: np.ndarray, target_velocity: np.ndarray, contacts: tuple[str, ...],
             polygon: SupportPolygon, config, *, com_target: np.ndarray | None = None,
             swing: SwingTask | None = None, kinematics_current: bool = False) -> BalanceQP:
    """Build the balance QP at configuration ``q_state`` (``(nq,)``); fresh arrays each call.

    Args:
        target_velocity: ``(n_joints,)`` rad/s, the joints' desired velocity (eq. 34).
        contacts: sides (``"left"``, ``"right"``) whose soles are fixed (eq. 35).
        polygon: the support polygon the COM projection must stay inside, ``d_s`` from its edges.
        config: the :class:`~imitate_eval.config.BalanceConfig` (or a whole ``Config``).
        com_target: ``(2,)`` world x-y the COM should move towards (the shift before a lift);
            adds ``w_c/2 ||J_xy v - v_com||^2`` with ``v_com`` the gain times the error, capped at
            ``com_shift_speed_m_s``.
        swing: a desired twist of the swinging sole, added as ``w_s/2 ||J_sole v - twist||^2``.
        kinematics_current: the robot was already ``update``-d at ``q_state``.
    """
    return QPBuilder(robot, config).build(
        np.asarray(q_state, dtype=float), np.asarray(target_velocity, dtype=float),
        tuple(contacts), polygon, com_target=com_target, swing=swing,
        kinematics_current=kinematics_current)


class _Factor:
    """``P^-1`` applied to vectors and matrices: elementwise for a positive diagonal P, else by a
    Cholesky factorisation. A P that is only semidefinite is made definite by adding ``A'A`` and
    ``A'b`` to ``-q``: on ``A x = b`` that adds a constant to the cost, so the constrained
    minimiser is unchanged. Raises ``LinAlgError`` if even that is not definite."""

    def __init__(self, P: np.ndarray, q: np.ndarray, A: np.ndarray, b: np.ndarray,
                 inverse_diagonal: np.ndarray | None) -> None:
        self.inverse = inverse_diagonal
        self.q = q
        if inverse_diagonal is not None:
            self.inverse_column = inverse_diagonal[:, None]
            return
        self.cholesky, info = dpotrf(P, lower=0, clean=1)
        if info != 0:
            self.cholesky, info = dpotrf(P + A.T @ A, lower=0, clean=1)
            if info != 0:
                raise np.linalg.LinAlgError("P is not definite on the equality set")
            self.q = q - A.T @ b

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        if self.inverse is not None:
            return rhs * (self.inverse if rhs.ndim == 1 else self.inverse_column)
        return dpotrs(self.cholesky, rhs, lower=0)[0]


def _solve_spd(M: np.ndarray, rhs: np.ndarray) -> np.ndarray | None:
    """``M^-1 rhs`` for a symmetric positive semidefinite M; a tiny ridge if M is singular."""
    _, x, info = dposv(M, rhs, lower=0)
    if info == 0:
        return x
    ridge = 1e-12 * max(float(M.trace()) / len(M), 1e-300)
    _, x, info = dposv(M + ridge * np.eye(len(M)), rhs, lower=0)
    return x if info == 0 else None


def _constrained(factor: _Factor, x0: np.ndarray, A: np.ndarray, scaled_At: np.ndarray,
                 b: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """``(x, lam)`` minimising the cost subject to ``A x = b``, with ``P x + q + A' lam = 0``.

    Schur complement: ``(A P^-1 A') lam = A x0 - b`` and ``x = x0 - P^-1 A' lam``. A
    rank-deficient A (straight knees in double support, a bound row repeating a contact row) is
    handled by a tiny ridge on ``lam``: a direction of ``lam`` in the null space of ``A'`` does not
    change x. One step of iterative refinement follows if needed. None if ``A x = b`` cannot be
    met (inconsistent equalities).
    """
    if A.shape[0] == 0:
        return x0, np.zeros(0)
    M = A @ scaled_At
    rhs = A @ x0
    rhs -= b
    lam = _solve_spd(M, rhs)
    if lam is None:
        return None
    x = x0 - scaled_At @ lam
    residual = A @ x
    residual -= b
    # rhs = A x0 - b carries the scale of b too.
    tolerance = EQUALITY_TOL * (1.0 + abs(rhs).max())
    if abs(residual).max() > tolerance:
        correction = _solve_spd(M, residual)
        if correction is None:
            return None
        lam += correction
        x = x0 - scaled_At @ lam
        residual = A @ x - b
        error = abs(residual).max()
        if not error <= tolerance:   # also catches NaN
            return None
    return x, lam


def equality_optimum(P: np.ndarray, q: np.ndarray, A: np.ndarray, b: np.ndarray, *,
                     inverse_diagonal: np.ndarray | None = None) -> np.ndarray | None:
    """Minimiser ``(n,)`` of ``1/2 x'Px + q'x`` subject to ``A x = b`` (closed-form KKT), or None
    when the equalities are inconsistent or P cannot be made definite on their null space.

    ``inverse_diagonal``: ``1 / diag(P)`` for a diagonal P (then P itself is not read). A zero
    entry stands for an infinite weight: that coordinate is held at zero.
    """
    try:
        factor = _Factor(P, q, A, b, inverse_diagonal)
    except np.linalg.LinAlgError:
        return None
    x0 = -factor.solve(factor.q)
    solution = _constrained(factor, x0, A, factor.solve(A.T), b)
    return None if solution is None else solution[0]


def least_norm_solution(A: np.ndarray, b: np.ndarray, inverse_weights: np.ndarray,
                        b_max: float | None = None) -> np.ndarray | None:
    """Minimiser ``(n,)`` of ``1/2 sum_i x_i^2 / inverse_weights_i`` subject to ``A x = b``: the
    case of :func:`equality_optimum` with a diagonal P and no linear term, written out for the
    contact projection's Gauss-Newton steps (the same operations, without the generic set-up).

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


class _WorkingSetSolver:
    """Equality-constrained minimisers with any subset W of the inequality rows held tight.

    ``K = [A_eq; G]``; the Schur system of a working set is built from the equality rows and the
    rows of W only, so that an active-set iteration costs one small Cholesky solve.
    """

    def __init__(self, qp: BalanceQP) -> None:
        self.factor = factor = _Factor(qp.P, qp.q, qp.A_eq, qp.b_eq, qp.inverse_diagonal)
        self.n_eq = qp.A_eq.shape[0]
        self.K = np.vstack([qp.A_eq, qp.G])
        self.x0 = -factor.solve(factor.q)
        self.bh = np.concatenate([qp.b_eq, qp.h])
        self.eq_rows = np.arange(self.n_eq)

    def solve(self, working: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """``(x, mu, Gx)``: the minimiser with A_eq x = b_eq and G_W x = h_W, the multipliers
        ``mu`` of the W rows (in W's order) and ``G x``; None if those rows cannot all hold."""
        n_eq = self.n_eq
        rows = np.concatenate([self.eq_rows, n_eq + np.asarray(working, dtype=np.intp)])
        A = self.K[rows]
        solution = _constrained(self.factor, self.x0, A, self.factor.solve(A.T), self.bh[rows])
        if solution is None:
            return None
        x, lam = solution
        return x, lam[n_eq:], self.K[n_eq:] @ x


def _active_set(qp: BalanceQP, start: list[int]) -> tuple[np.ndarray, list[int]] | None:
    """The QP's minimiser by closed-form active-set iterations, or None.

    Every point returned carries its optimality certificate, the KKT conditions of the convex
    QP: it satisfies every equality and inequality, and the multipliers of the tight rows are
    non-negative (``P x + q + A_eq' lam + G_W' mu = 0, mu >= 0``), which for a convex QP is
    sufficient. Two searches:

    1. from the warm start ``start`` (the previous step's tight rows) or, without one, from the
       rows the equality optimum violates: hold those rows tight, add every violated row, drop
       the most negative multiplier; cheap when the active set has not changed much since the
       last step, but without a step-length safeguard (it may not converge, or reach a working
       set that cannot hold: rows coupled by the closed chain of both feet);
    2. otherwise the primal active-set method (Nocedal & Wright, Numerical Optimization,
       Algorithm 16.3) from ``v = 0``, which is feasible whenever the joints are inside their
       limits (the contact rows have b = 0 and the COM and ground rows have h >= 0): steps
       towards the working set's minimiser, stopped by the first blocking row.
    """
    try:
        system = _WorkingSetSolver(qp)
    except np.linalg.LinAlgError:
        return None
    h = qp.h

    # 1. Warm start.
    working = list(dict.fromkeys(start))
    for _ in range(WARM_START_MAX_ITER):
        solution = system.solve(working)
        if solution is None:
            break
        x, mu, Gx = solution
        violation = Gx - h
        violation[working] = -np.inf
        violated = np.flatnonzero(violation > FEASIBILITY_TOL)
        if len(violated):
            working = working + violated.tolist()
            continue
        if len(mu) and mu.min() < -MULTIPLIER_TOL:
            del working[int(np.argmin(mu))]
            continue
        return x, working

    # 2. Primal active set from the feasible point v = 0.
    if (h < -FEASIBILITY_TOL).any() or (abs(qp.b_eq) > FEASIBILITY_TOL).any():
        return None
    x = np.zeros_like(system.x0)
    Gx = np.zeros_like(h)
    working = []
    for _ in range(ACTIVE_SET_MAX_ITER):
        solution = system.solve(working)
        if solution is None:
            return None
        x_w, mu, Gx_w = solution
        step = x_w - x
        if abs(step).max() <= 1e-12 * (1.0 + abs(x).max()):
            if not len(mu) or mu.min() >= -MULTIPLIER_TOL:
                return x_w, working
            del working[int(np.argmin(mu))]
            continue
        growth = Gx_w - Gx
        growth[working] = 0.0
        blocking = np.flatnonzero(growth > 1e-14)
        alpha, block = 1.0, -1
        if len(blocking):
            ratios = (h[blocking] - Gx[blocking]) / growth[blocking]
            i = int(np.argmin(ratios))
            if ratios[i] < 1.0:
                alpha, block = max(float(ratios[i]), 0.0), int(blocking[i])
        x = x + alpha * step
        Gx = qp.G @ x
        if block >= 0:
            working.append(block)
    return None


#: Newton iterations of the structured dual solver before it hands over to the generic paths.
DUAL_MAX_SOLVES = 12


def _solve_structured(qp: BalanceQP, previous: BalanceStep | None) -> BalanceStep | None:
    """The QP's minimiser from its :class:`QPStructure`, with its optimality certificate; None
    if the iterations do not settle (the caller then uses the generic paths).

    The cost is diagonal in z and the box is separable, so for any multipliers ``lam`` of the
    equality rows and of a working set W of general rows (``K = [eq_rows; ineq_rows[W]]``,
    right-hand side r) the Lagrangian's minimiser over the box is explicit::

        y(lam) = -(linear + K' lam) / weights,        z(lam) = clip(y(lam), lower, upper).

    Coordinates in no row of K (the arms and head while no COM row is active: the contact rows
    do not involve them) have ``(K' lam)_j = 0``: they get their clipped target velocity, which
    is the exact solution of their own box problem, the QP separating into that box and the
    rest. ``z(lam)`` minimises the Lagrangian over the box, so z is the QP's minimiser as soon
    as ``K z = r`` (within EQUALITY_TOL), the multipliers of W are >= 0 and every other general
    row holds: these are the KKT conditions, with box multipliers ``weights * |y - z|`` >= 0 by
    construction. That is the certificate checked before returning.

    ``lam`` maximises the concave dual ``phi(lam) = min_box L(z, lam)``, whose gradient is
    ``K z(lam) - r``, by Newton's method: the generalised Hessian is ``-K diag(free / weights)
    K'`` (free: coordinates not clipped), so a Newton step is one Schur-complement solve, the
    closed form of the equality-constrained problem with the clipped coordinates held at their
    bounds. A step that overshoots the dual's maximum along its direction (a coordinate jumping
    from one bound to the other) is cut back by an exact line search. W changes as in an active
    set method: rows with a negative multiplier leave, violated rows enter. The ``previous``
    step's multipliers and working set are the starting point; when the active set has not
    changed since, one Newton step lands on the optimum. The iterations run compiled
    (:func:`imitate_eval.qp_kernels.dual_solve`); this function prepares and reads them.
    """
    s = qp.structure
    n_eq, p = s.eq_rows.shape[0], s.ineq_rhs.shape[0]
    size = s.weights.shape[0]
    # The compiled solver reads these by index, unchecked.
    if (s.eq_rows.shape != (n_eq, size) or s.eq_rhs.shape != (n_eq,)
            or s.ineq_rows.shape != (p, size) or s.inverse_weights.shape != (size,)
            or s.lower.shape != (size,) or s.upper.shape != (size,)
            or s.unconstrained.shape != (size,)):
        raise ValueError("QPStructure: the shapes of its rows, bounds and weights do not fit")
    lam, working = _NO_MULTIPLIERS, _NO_ROWS
    if previous is not None and previous.multipliers is not None and previous.n_general == p:
        if previous.multipliers.shape[0] == n_eq + len(previous.working):
            lam, working = previous.multipliers, previous.working_rows
            if working is None:
                working = np.asarray(previous.working, dtype=np.int64)
    if lam.shape[0] != n_eq + working.shape[0]:
        lam = np.zeros(n_eq)
    z, y = np.empty(size), np.empty(size)
    lam_out, working_out = np.empty(n_eq + p), np.empty(p, dtype=np.int64)
    # The residual tolerance is relative to the size of the targets, as the generic closed
    # form's test is relative to its right-hand side: the rows are O(1) (m/s or rad/s per unit
    # of z, dt-scaled for the COM rows), so this bounds the residual at EQUALITY_TOL of the
    # velocities' scale.
    code, n_working, solves = qp_kernels.dual_solve(
        s.eq_rows, s.eq_rhs, s.ineq_rows, s.ineq_rhs, s.inverse_weights, s.lower, s.upper,
        s.unconstrained, lam, working, EQUALITY_TOL, DUAL_MAX_SOLVES, FEASIBILITY_TOL,
        MULTIPLIER_TOL, z, y, lam_out, working_out)
    if code == qp_kernels.DUAL_FAILED:
        return None
    working_rows = working_out[:n_working]
    return BalanceStep(z[:qp.q.shape[0]], False, _DUAL_STATUS[code],
                       _ActiveRows(s, y, z, working_rows), qp.labels_ineq,
                       lam_out[:n_eq + n_working], tuple(working_rows.tolist()), p, solves,
                       working_rows)


_DUAL_STATUS = {qp_kernels.DUAL_CLOSED_FORM: "closed_form", qp_kernels.DUAL_CLIPPED: "clipped",
                qp_kernels.DUAL_ACTIVE_SET: "active_set"}
_NO_MULTIPLIERS = np.zeros(0)
_NO_ROWS = np.zeros(0, dtype=np.int64)


class _ActiveRows:
    """The tight rows of a structured solution, worked out when asked for (most steps never
    are): the bound row of each clipped coordinate (``z != y``), then the working rows."""

    __slots__ = ("structure", "y", "z", "working")

    def __init__(self, structure: QPStructure, y: np.ndarray, z: np.ndarray,
                 working: list[int]) -> None:
        self.structure, self.y, self.z, self.working = structure, y, z, working

    def __call__(self) -> np.ndarray:
        s, y, z = self.structure, self.y, self.z
        index = np.flatnonzero(z != y)
        box = np.where(y[index] > z[index], s.upper_row[index], s.lower_row[index])
        return np.concatenate([box, s.n_box + np.asarray(self.working, dtype=np.intp)])


def solve_qp(qp: BalanceQP, *, frame: int, time_s: float, warm_start: tuple[str, ...] = (),
             previous: BalanceStep | None = None, method: str = "auto") -> BalanceStep:
    """Solve ``qp``; ``frame`` and ``time_s`` only label a failure.

    Paths, first to last (see :data:`PATHS`):

    1. With a :class:`QPStructure` (every QP of :class:`QPBuilder` with a positive base
       weight): the structured dual active set of :func:`_solve_structured`, warm-started from
       the ``previous`` step's multipliers. Its answer carries the KKT certificate.
    2. Generic, on the plain matrices: the minimiser of the equality-constrained problem in
       closed form. The QP's feasible set is a subset of the equality set, so if that minimiser
       also satisfies every inequality it is the QP's minimiser too (the unique one: the cost is
       strictly convex on the equality set). Next, closed-form active-set iterations
       (:func:`_active_set`), each answer certified by the KKT conditions; given ``warm_start``
       (tight rows, by label) they come first.
    3. Clarabel; if it reports no solution, a :class:`~imitate_eval.errors.SolverError` names
       the frame, the time and the status.

    ``method="generic"`` skips path 1 and ``method="clarabel"`` paths 1 and 2 (references for
    tests and benchmarks).
    """
    if method not in ("auto", "generic", "clarabel"):
        raise ValueError(f"method must be 'auto', 'generic' or 'clarabel', got {method!r}")
    if method == "clarabel":
        return _solve_clarabel(qp, frame=frame, time_s=time_s)
    if method == "auto" and qp.structure is not None:
        step = _solve_structured(qp, previous)
        if step is not None:
            return step
    start: list[int] = []
    if warm_start:
        index = {label: i for i, label in enumerate(qp.labels_ineq)}
        start = [index[label] for label in warm_start if label in index]
    if not start:
        x = equality_optimum(qp.P, qp.q, qp.A_eq, qp.b_eq,
                             inverse_diagonal=qp.inverse_diagonal)
        if x is None:
            return _solve_clarabel(qp, frame=frame, time_s=time_s)
        if (qp.G @ x <= qp.h + FEASIBILITY_TOL).all():
            return BalanceStep(v=x, used_clarabel=False, status="closed_form")
    found = _active_set(qp, start)
    if found is not None:
        x, working = found
        if not working:
            return BalanceStep(v=x, used_clarabel=False, status="closed_form")
        return BalanceStep(v=x, used_clarabel=False, status="primal_active_set",
                           rows=tuple(working), labels=qp.labels_ineq)
    return _solve_clarabel(qp, frame=frame, time_s=time_s)


def _solve_clarabel(qp: BalanceQP, *, frame: int, time_s: float) -> BalanceStep:
    import clarabel
    from scipy import sparse

    n_eq, n_ineq = qp.A_eq.shape[0], qp.G.shape[0]
    A = sparse.csc_matrix(np.vstack([qp.A_eq, qp.G]))
    b = np.concatenate([qp.b_eq, qp.h])
    cones = []
    if n_eq:
        cones.append(clarabel.ZeroConeT(n_eq))
    if n_ineq:
        cones.append(clarabel.NonnegativeConeT(n_ineq))
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    # Tighter than the defaults (1e-8): the answer is integrated 50 times a second.
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = 1e-10
    P = sparse.triu(sparse.csc_matrix(qp.P), format="csc")
    try:
        solution = clarabel.DefaultSolver(P, qp.q, A, b, cones, settings).solve()
    except Exception as exc:  # a malformed problem inside the Rust solver
        raise SolverError(f"Clarabel raised {type(exc).__name__}: {exc}", frame=frame,
                          time_s=time_s, status="exception") from exc
    status = str(solution.status).rsplit(".", 1)[-1]
    x = np.asarray(solution.x, dtype=float)
    if status not in ("Solved", "AlmostSolved") or not np.all(np.isfinite(x)):
        raise SolverError(_describe_violation(qp, x), frame=frame, time_s=time_s, status=status)
    tight = np.flatnonzero(qp.G @ x >= qp.h - 1e-7)
    return BalanceStep(v=x, used_clarabel=True, status=status, rows=tuple(tight.tolist()),
                       labels=qp.labels_ineq)


def _describe_violation(qp: BalanceQP, x: np.ndarray) -> str:
    """Name the constraint the solver's last iterate violates most (a hint for the user)."""
    n_eq, n_ineq = qp.A_eq.shape[0], qp.G.shape[0]
    where = f"{n_eq} equalities, {n_ineq} inequalities"
    if x.shape != qp.q.shape or not np.all(np.isfinite(x)):
        return where
    violations = np.concatenate([np.abs(qp.A_eq @ x - qp.b_eq), qp.G @ x - qp.h])
    labels = qp.labels_eq + qp.labels_ineq
    if not len(violations):
        return where
    worst = int(np.argmax(violations))
    return f"{where}; most violated: {labels[worst]} by {violations[worst]:.3g}"
