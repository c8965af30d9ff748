"""Compiled inner loops of the balance stage (numba): the structured dual solver, the rows the
builder fills at every step, and the contact projection's arithmetic.

Why compiled: each balancer step works on a handful of arrays of 30 entries or so, and every
numpy call on arrays that small costs about a microsecond of interpreter and dispatch overhead,
against a few nanoseconds of arithmetic. The step used to make about a hundred such calls; here
the same algorithms run as loops in machine code. The maths is that of :mod:`imitate_eval.
balance` (the docstrings there derive it); this module holds only the arithmetic, on plain
float64 arrays, no Pinocchio objects. Functions are compiled on first use and cached beside the
package (``cache=True``), so a later process loads them in well under a second.
"""

from __future__ import annotations

import numpy as np
from numba import njit

#: Return codes of :func:`dual_solve`.
DUAL_FAILED, DUAL_CLOSED_FORM, DUAL_CLIPPED, DUAL_ACTIVE_SET = 0, 1, 2, 3


# Python's (and numba's) max(a, b) drops a NaN in b; these keep it, so that a NaN anywhere in
# the inputs shows in the result (and fails the tests made on it) instead of vanishing.
@njit(cache=True)
def _max_keep_nan(a, b):
    if a != a or b != b:
        return np.nan
    return b if b > a else a


@njit(cache=True)
def _min_keep_nan(a, b):
    if a != a or b != b:
        return np.nan
    return b if b < a else a


@njit(cache=True)
def _cholesky_solve(M, rhs, out):
    """``out = M^-1 rhs`` for a symmetric positive definite ``(m, m)`` M by its Cholesky
    factorisation (a copy of M is factored); False if a pivot is not positive (or NaN), the
    test LAPACK's dpotrf makes."""
    m = M.shape[0]
    L = np.empty((m, m))
    for j in range(m):
        s = M[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return False
        d = np.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, m):
            t = M[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / d
    for i in range(m):           # L w = rhs
        t = rhs[i]
        for k in range(i):
            t -= L[i, k] * out[k]
        out[i] = t / L[i, i]
    for i in range(m - 1, -1, -1):   # L' out = w
        t = out[i]
        for k in range(i + 1, m):
            t -= L[k, i] * out[k]
        out[i] = t / L[i, i]
    return True


@njit(cache=True)
def solve_spd(M, rhs, out):
    """``out = M^-1 rhs`` for a symmetric positive semidefinite M, with a tiny ridge
    (1e-12 of the mean diagonal) if M is singular; False if even that fails."""
    if _cholesky_solve(M, rhs, out):
        return True
    m = M.shape[0]
    trace = 0.0
    for i in range(m):
        trace += M[i, i]
    ridge = 1e-12 * max(trace / m, 1e-300)
    R = M.copy()
    for i in range(m):
        R[i, i] += ridge
    return _cholesky_solve(R, rhs, out)


@njit(cache=True)
def _gram(scaled, A, m):
    """The symmetric ``(m, m)`` matrix ``scaled[:m] A[:m]'`` (``scaled`` = A with its columns
    weighted: a Schur complement ``A W A'``)."""
    n = A.shape[1]
    out = np.empty((m, m))
    for i in range(m):
        for k in range(i + 1):
            s = 0.0
            for j in range(n):
                s += scaled[i, j] * A[k, j]
            out[i, k] = s
            out[k, i] = s
    return out


@njit(cache=True)
def _evaluate(K, r, m, inverse, unconstrained, lower, upper, lam, y, z, residual):
    """``y = unconstrained - diag(inverse) K[:m]' lam``, ``z = clip(y)``, ``residual = K[:m] z -
    r[:m]``; returns ``|residual|^2``."""
    n = y.shape[0]
    for j in range(n):
        y[j] = unconstrained[j]
    for i in range(m):
        li = lam[i]
        if li != 0.0:
            for j in range(n):
                y[j] -= K[i, j] * inverse[j] * li
    for j in range(n):
        zj = min(y[j], upper[j])
        z[j] = max(zj, lower[j])
    error = 0.0
    for i in range(m):
        s = 0.0
        for j in range(n):
            s += K[i, j] * z[j]
        s -= r[i]
        residual[i] = s
        error += s * s
    return error


@njit(cache=True)
def _line_search(y, dy, lower, upper, g, slope0, offset):
    """The step t in (0, 1] maximising the dual along a Newton direction.

    Along ``lam + t dlam`` the Lagrangian's box minimiser is ``clip(y + t dy)`` and the dual's
    derivative is ``phi'(t) = g . clip(y + t dy) - offset`` (``g = K' dlam``, ``offset = dlam .
    r``): piecewise linear and non-increasing (the dual is concave), ``slope0 = phi'(0) > 0``.
    Its root is found exactly, between the breakpoints where a coordinate meets a bound.
    """
    n = y.shape[0]
    breaks = np.empty(2 * n + 1)
    count = 0
    for j in range(n):
        if dy[j] != 0.0:
            for bound in (lower[j], upper[j]):
                t = (bound - y[j]) / dy[j]
                if t > 0.0 and t < 1.0:
                    breaks[count] = t
                    count += 1
    breaks[:count] = np.sort(breaks[:count])
    breaks[count] = 1.0
    t_before, slope_before = 0.0, slope0
    for b in range(count + 1):
        t = breaks[b]
        slope = -offset
        for j in range(n):
            zj = max(min(y[j] + t * dy[j], upper[j]), lower[j])
            slope += zj * g[j]
        if slope <= 0.0:
            if not slope_before > slope:     # flat: no better point than t_before
                return max(t_before, 1e-12)
            return t_before + (t - t_before) * slope_before / (slope_before - slope)
        t_before, slope_before = t, slope
    # The slope is still positive at t = 1: not reached from the solver, which searches only
    # when the slope at 1 is negative (up to rounding, which this covers): the full step.
    return 1.0


@njit(cache=True)
def dual_solve(E, e, G, h, inverse, lower, upper, linear, lam_start, working_start,
               equality_tol, max_solves, feasibility_tol, multiplier_tol, z, y, lam_out,
               working_out):
    """The structured dual active set of ``balance._solve_structured``.

    Inputs: the QP's equality rows ``E`` ``(n_eq, n)`` and right-hand side ``e``, the general
    inequality rows ``G`` ``(p, n)``, ``h``; the cost's inverse weights, the bounds and the
    cost's linear term (its own minimiser is ``-linear * inverse``); the starting multipliers
    ``lam_start`` ``(n_eq + w,)`` and working set ``working_start`` ``(w,)``; the residual
    tolerance, relative to the size of the targets (``|K z - r| <= equality_tol (1 +
    |linear * inverse|)``), and the budget of Schur solves. Outputs: ``z`` and ``y`` ``(n,)``;
    ``lam_out`` ``(n_eq + p,)`` and ``working_out`` ``(p,)`` hold the final multipliers and
    working set in their first entries.

    Returns ``(code, n_working, solves)``: ``code`` one of DUAL_* (FAILED: no certified answer
    within the budget; the caller restarts or falls back to Clarabel).
    """
    n_eq, n = E.shape
    p = h.shape[0]
    m_max = n_eq + p
    unconstrained = np.empty(n)
    size2 = 0.0
    for j in range(n):
        unconstrained[j] = -linear[j] * inverse[j]
        size2 += unconstrained[j] * unconstrained[j]
    tolerance2 = equality_tol * equality_tol * (1.0 + size2)
    K = np.empty((m_max, n))
    r = np.empty(m_max)
    K[:n_eq] = E
    r[:n_eq] = e
    lam = np.zeros(m_max)
    working = np.empty(p, dtype=np.int64)
    w = working_start.shape[0]
    for i in range(n_eq + w):
        lam[i] = lam_start[i]
    for i in range(w):
        row = working_start[i]
        working[i] = row
        K[n_eq + i] = G[row]
        r[n_eq + i] = h[row]
    m = n_eq + w

    residual = np.empty(m_max)
    y_next = np.empty(n)
    z_next = np.empty(n)
    residual_next = np.empty(m_max)
    lam_next = np.empty(m_max)
    direction = np.empty(m_max)
    scaled_free = np.empty((m_max, n))
    slack = np.empty(p)
    in_working = np.zeros(p, dtype=np.bool_)
    for i in range(w):
        in_working[working[i]] = True

    error = _evaluate(K, r, m, inverse, unconstrained, lower, upper, lam, y, z, residual)
    solves = 0
    for _ in range(3 * max_solves):
        if error <= tolerance2:
            if w > 0:
                mu_min = lam[n_eq]
                for i in range(1, w):
                    mu_min = _min_keep_nan(mu_min, lam[n_eq + i])
                if mu_min < -multiplier_tol:
                    # Rows with a negative multiplier leave the working set.
                    kept = 0
                    for i in range(w):
                        if lam[n_eq + i] >= -multiplier_tol:
                            working[kept] = working[i]
                            lam[n_eq + kept] = lam[n_eq + i]
                            K[n_eq + kept] = K[n_eq + i]
                            r[n_eq + kept] = r[n_eq + i]
                            kept += 1
                        else:
                            in_working[working[i]] = False
                    w = kept
                    m = n_eq + w
                    error = _evaluate(K, r, m, inverse, unconstrained, lower, upper, lam, y,
                                      z, residual)
                    continue
            if p > 0:
                worst = -np.inf
                for i in range(p):
                    if in_working[i]:
                        slack[i] = -np.inf
                        continue
                    s = -h[i]
                    for j in range(n):
                        s += G[i, j] * z[j]
                    slack[i] = s
                    worst = _max_keep_nan(worst, s)
                if not worst <= feasibility_tol:
                    # The violated rows join the working set with multiplier 0: y and z do not
                    # change, the residual gains their slacks. (A NaN row joins too: the
                    # residual is then NaN, which no certificate accepts.)
                    for i in range(p):
                        if not slack[i] <= feasibility_tol:
                            working[w] = i
                            in_working[i] = True
                            K[m] = G[i]
                            r[m] = h[i]
                            lam[m] = 0.0
                            residual[m] = slack[i]
                            error += slack[i] * slack[i]
                            w += 1
                            m += 1
                    continue
            for i in range(m):
                lam_out[i] = lam[i]
            for i in range(w):
                working_out[i] = working[i]
            if w > 0:
                return DUAL_ACTIVE_SET, w, solves
            clipped_any, coupled = False, False
            for j in range(n):
                if z[j] != y[j]:
                    clipped_any = True
                    for i in range(n_eq):
                        if E[i, j] != 0.0:
                            coupled = True
                            break
            if not clipped_any:
                return DUAL_CLOSED_FORM, w, solves
            return (DUAL_ACTIVE_SET if coupled else DUAL_CLIPPED), w, solves
        if solves == max_solves:
            return DUAL_FAILED, w, solves
        # Newton: (K diag(free / weights) K') dlam = K z - r.
        for i in range(m):
            for j in range(n):
                scaled_free[i, j] = K[i, j] * inverse[j] if z[j] == y[j] else 0.0
        solved = solve_spd(_gram(scaled_free, K, m), residual[:m], direction[:m])
        solves += 1
        if not solved:
            return DUAL_FAILED, w, solves
        for i in range(m):
            lam_next[i] = lam[i] + direction[i]
        error_next = _evaluate(K, r, m, inverse, unconstrained, lower, upper, lam_next,
                               y_next, z_next, residual_next)
        along = 0.0
        for i in range(m):
            along += direction[i] * residual_next[i]
        if error_next > tolerance2 and along < 0.0:
            # Past the dual's maximum along the direction: step to that maximum instead.
            g = np.zeros(n)
            for i in range(m):
                for j in range(n):
                    g[j] += K[i, j] * direction[i]
            slope0, offset = 0.0, 0.0
            for i in range(m):
                slope0 += direction[i] * residual[i]
                offset += direction[i] * r[i]
            t = _line_search(y, y_next - y, lower, upper, g, slope0, offset)
            for i in range(m):
                direction[i] *= t
                lam_next[i] = lam[i] + direction[i]
            error_next = _evaluate(K, r, m, inverse, unconstrained, lower, upper, lam_next,
                                   y_next, z_next, residual_next)
        for i in range(m):
            lam[i] = lam_next[i]
            residual[i] = residual_next[i]
        for j in range(n):
            y[j] = y_next[j]
            z[j] = z_next[j]
        error = error_next
    return DUAL_FAILED, w, solves


# ---------------------------------------------------------------------- the kinematics snapshot


@njit(cache=True)
def read_sole_placements(rotation_left, position_left, rotation_right, position_right, out):
    """``out`` ``(2, 4, 4)``: the homogeneous world-from-sole transforms ``[R p; 0 1]`` of the
    left then the right sole, from their rotations ``(3, 3)`` and origins ``(3,)``."""
    for s in range(2):
        rotation = rotation_left if s == 0 else rotation_right
        position = position_left if s == 0 else position_right
        for a in range(3):
            for b in range(3):
                out[s, a, b] = rotation[a, b]
            out[s, a, 3] = position[a]
            out[s, 3, a] = 0.0
        out[s, 3, 3] = 1.0


@njit(cache=True)
def sole_and_com_jacobians(joint_jacobians, com_jacobian, placements, support, fold_column,
                           fold_multiplier, with_com, out):
    """The soles' frame Jacobians and the COM Jacobian on the independent coordinates.

    ``joint_jacobians`` ``(6, N)``: Pinocchio's ``data.J`` (every joint's column, spatial
    velocity at the world origin, world axes); ``com_jacobian`` ``(3, N)``: ``data.Jcom``;
    ``placements`` ``(2, 4, 4)`` the soles' poses; ``support`` ``(2, N)`` bool, the columns of
    each sole's kinematic chain. Rows of ``out`` ``(12 [+ 3], n)``: per sole (left, right) the
    velocity of its origin with world axes (Pinocchio's LOCAL_WORLD_ALIGNED: linear ``v - p x
    w``, then angular ``w``, as ``getFrameJacobian`` computes it), then with ``with_com`` the
    COM rows. Columns are folded onto the independent coordinates: full column k adds
    ``fold_multiplier[k]`` times itself to column ``fold_column[k]`` (a mimic joint onto its
    master, ``Robot.velocity_map``), which is the product ``J_full @ velocity_map`` exactly
    (one non-zero per row of the map; a sum of the same two terms whatever its order).
    """
    rows, n = out.shape
    for r in range(rows):
        for c in range(n):
            out[r, c] = 0.0
    for k in range(joint_jacobians.shape[1]):
        c = fold_column[k]
        m = fold_multiplier[k]
        wx, wy, wz = joint_jacobians[3, k], joint_jacobians[4, k], joint_jacobians[5, k]
        for s in range(2):
            if not support[s, k]:
                continue
            px, py, pz = placements[s, 0, 3], placements[s, 1, 3], placements[s, 2, 3]
            out[6 * s, c] += m * (joint_jacobians[0, k] - (py * wz - pz * wy))
            out[6 * s + 1, c] += m * (joint_jacobians[1, k] - (pz * wx - px * wz))
            out[6 * s + 2, c] += m * (joint_jacobians[2, k] - (px * wy - py * wx))
            out[6 * s + 3, c] += m * wx
            out[6 * s + 4, c] += m * wy
            out[6 * s + 5, c] += m * wz
        if with_com:
            for i in range(3):
                out[12 + i, c] += m * com_jacobian[i, k]


@njit(cache=True)
def sole_kinematics(rotation_left, position_left, rotation_right, position_right,
                    joint_jacobians, com_jacobian, support, fold_column, fold_multiplier,
                    placements, jacobians):
    """:func:`read_sole_placements` into ``placements``, then :func:`sole_and_com_jacobians`
    with the COM rows into ``jacobians`` (one call for a whole snapshot)."""
    read_sole_placements(rotation_left, position_left, rotation_right, position_right,
                         placements)
    sole_and_com_jacobians(joint_jacobians, com_jacobian, placements, support, fold_column,
                           fold_multiplier, True, jacobians)


# ---------------------------------------------------------------------------- the QP's rows


@njit(cache=True)
def joint_velocity_bounds(q, dt, upper_over_dt, lower_over_dt, velocity_limit, lower, upper):
    """The bounds of ``balance_tasks.JointLimits`` on v ``(nv,)``: the base unbounded, joint j
    ``v_j <= (upper_j + tol)/dt - q_j/dt`` and ``-v_j <= q_j/dt - (lower_j - tol)/dt`` (``q``
    the configuration, joints from index 7), each bound clipped to ``[-v_max, v_max]``."""
    for j in range(6):
        lower[j] = -np.inf
        upper[j] = np.inf
    for j in range(velocity_limit.shape[0]):
        over_dt = q[7 + j] / dt
        vmax = velocity_limit[j]
        bound = min(upper_over_dt[j] - over_dt, vmax)
        upper[6 + j] = max(bound, -vmax)
        bound = min(over_dt - lower_over_dt[j], vmax)
        lower[6 + j] = -max(bound, -vmax)


@njit(cache=True)
def com_polygon_rows(normals, offsets, com, jacobians, margin, dt, rows, rhs):
    """The rows of ``balance_tasks.ComInPolygon``: ``rows[i] = dt n_i . J_xy`` and ``rhs[i] =
    max(b_i - n_i . c_xy - margin, 0)`` (``jacobians``: a snapshot's, the COM's rows 12-14)."""
    nv = jacobians.shape[1]
    for i in range(normals.shape[0]):
        a, b = dt * normals[i, 0], dt * normals[i, 1]
        for j in range(nv):
            rows[i, j] = a * jacobians[12, j] + b * jacobians[13, j]
        distance = offsets[i] - (normals[i, 0] * com[0] + normals[i, 1] * com[1])
        rhs[i] = max(distance - margin, 0.0)


@njit(cache=True)
def ground_row(jacobians, placements, side, dt, rows, rhs):
    """The row of ``balance_tasks.GroundClearance``: ``-dt J_z v <= max(z, 0)`` for sole
    ``side`` (0 left, 1 right) of a snapshot (``jacobians`` ``(15, nv)``, ``placements``)."""
    r = 6 * side + 2
    for j in range(jacobians.shape[1]):
        rows[0, j] = jacobians[r, j] * -dt
    z = placements[side, 2, 3]
    rhs[0] = 0.0 if 0.0 > z else z      # Python's max(z, 0.0): z unless 0 is larger


@njit(cache=True)
def least_slack(normals, offsets, point):
    """``min_i b_i - n_i . p`` over a polygon's half-planes, ``p = point[:2]``: >= 0 iff the
    point is inside (NaN for a NaN point)."""
    x, y = point[0], point[1]
    least = np.inf
    for i in range(normals.shape[0]):
        least = _min_keep_nan(least, offsets[i] - (normals[i, 0] * x + normals[i, 1] * y))
    return least


@njit(cache=True)
def scaled_into(out, start, values, factor):
    """``out[start:start + len(values)] = factor * values`` (the linear cost of a task)."""
    for i in range(values.shape[0]):
        out[start + i] = factor * values[i]


# ------------------------------------------------------------------ integration on the robot


@njit(cache=True)
def integrate_configuration(q, v, dt, out):
    """``out = q (+) v dt`` for a free-flyer base (``q[:7]`` = position, quaternion x y z w;
    ``v[:6]`` = linear, angular velocity in the base frame) and additive joints.

    The base moves by the exponential of the twist, ``M1 = M0 exp6(v dt)`` (the free flyer's
    integration in Pinocchio): rotation ``R0 exp3(w)``, position ``p0 + R0 V(w) u`` with ``V =
    I + (1 - cos t)/t^2 [w] + (t - sin t)/t^3 [w]^2``, ``t = |w|``; the quaternion is that of
    ``R0 exp3(w)``, normalised, with the sign that keeps it nearest ``q``'s.
    """
    ux, uy, uz = v[0] * dt, v[1] * dt, v[2] * dt
    wx, wy, wz = v[3] * dt, v[4] * dt, v[5] * dt
    t2 = wx * wx + wy * wy + wz * wz
    t = np.sqrt(t2)
    if t < 1e-4:
        # Series (the closed forms are 0/0 at t = 0): the first term left out is below 1e-27.
        t4 = t2 * t2
        a = 0.5 - t2 / 24.0 + t4 / 720.0
        b = 1.0 / 6.0 - t2 / 120.0 + t4 / 5040.0
        half_cos = 1.0 - t2 / 8.0 + t4 / 384.0
        half_sinc = 0.5 - t2 / 48.0 + t4 / 3840.0
    else:
        half_sinc = np.sin(0.5 * t) / t
        half_cos = np.cos(0.5 * t)
        # 1 - cos t = 2 sin^2(t/2): without the cancellation of 1 - cos t, which would cost
        # eps / t of the displacement. That of t - sin t costs only about eps of it (b
        # multiplies a term of order t^2).
        a = 2.0 * half_sinc * half_sinc
        b = (t - np.sin(t)) / (t2 * t)
    # V u = u + a (w x u) + b (w x (w x u))
    cx, cy, cz = wy * uz - wz * uy, wz * ux - wx * uz, wx * uy - wy * ux
    ccx, ccy, ccz = wy * cz - wz * cy, wz * cx - wx * cz, wx * cy - wy * cx
    dx, dy, dz = ux + a * cx + b * ccx, uy + a * cy + b * ccy, uz + a * cz + b * ccz
    x0, y0, z0, w0 = q[3], q[4], q[5], q[6]
    # R0 d by the quaternion: d + 2 w0 (r x d) + 2 r x (r x d), r = (x0, y0, z0).
    rx, ry, rz = y0 * dz - z0 * dy, z0 * dx - x0 * dz, x0 * dy - y0 * dx
    rrx, rry, rrz = y0 * rz - z0 * ry, z0 * rx - x0 * rz, x0 * ry - y0 * rx
    out[0] = q[0] + dx + 2.0 * (w0 * rx + rrx)
    out[1] = q[1] + dy + 2.0 * (w0 * ry + rry)
    out[2] = q[2] + dz + 2.0 * (w0 * rz + rrz)
    # q0 * (cos(t/2), sin(t/2) w / t)
    sx, sy, sz, sw = half_sinc * wx, half_sinc * wy, half_sinc * wz, half_cos
    qx = w0 * sx + x0 * sw + y0 * sz - z0 * sy
    qy = w0 * sy - x0 * sz + y0 * sw + z0 * sx
    qz = w0 * sz + x0 * sy - y0 * sx + z0 * sw
    qw = w0 * sw - x0 * sx - y0 * sy - z0 * sz
    # The sign nearer the start (q and -q are the same rotation), as Pinocchio chooses it: the
    # quaternion moves continuously.
    norm = np.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    if qx * x0 + qy * y0 + qz * z0 + qw * w0 < 0.0:
        norm = -norm
    out[3], out[4], out[5], out[6] = qx / norm, qy / norm, qz / norm, qw / norm
    for j in range(7, q.shape[0]):
        out[j] = q[j] + v[j - 1] * dt


# -------------------------------------------------------------------- the contact projection


@njit(cache=True)
def sole_pose_error(placements, goal_rotations, goal_positions, error):
    """The soles' pose errors ``error`` ``(6 k,)`` from their ``(k, 4, 4)`` placements ``[R p;
    0 1]`` and goal poses ``(k, 3, 3)``, ``(k, 3)``; returns ``max |error|``.

    Per sole: ``p - p_goal`` (m), then ``(E12 - E21, E20 - E02, E01 - E10) / 2`` with ``E =
    R_goal R'`` (rad): minus the axial vector of E's skew part, which is ``sin(angle) axis`` of
    the rotation from R to R_goal (relative error ``angle^2 / 6`` against the exact rotation
    vector: 2e-7 at a milliradian, the sole errors being far below that).
    """
    largest = 0.0
    for s in range(placements.shape[0]):
        for a in range(3):
            e = placements[s, a, 3] - goal_positions[s, a]
            error[6 * s + a] = e
            largest = _max_keep_nan(largest, abs(e))
        for axis in range(3):
            m, n = (axis + 1) % 3, (axis + 2) % 3
            e_mn, e_nm = 0.0, 0.0
            for c in range(3):
                e_mn += goal_rotations[s, m, c] * placements[s, n, c]
                e_nm += goal_rotations[s, n, c] * placements[s, m, c]
            e = 0.5 * (e_mn - e_nm)
            error[6 * s + 3 + axis] = e
            largest = _max_keep_nan(largest, abs(e))
    return largest


@njit(cache=True)
def least_norm_solution(A, b, inverse_weights, tolerance, out):
    """``out`` = the minimiser of ``1/2 sum x_i^2 / inverse_weights_i`` subject to ``A x = b``:
    ``W A' (A W A')^-1 b``, ``W = diag(inverse_weights)`` (see ``balance.least_norm_solution``),
    with one step of iterative refinement if ``max |A x - b|`` exceeds ``tolerance``. False if
    ``A x = b`` cannot be met."""
    m, n = A.shape
    scaled = np.empty((m, n))
    for i in range(m):
        for j in range(n):
            scaled[i, j] = A[i, j] * inverse_weights[j]
    schur = _gram(scaled, A, m)
    lam = np.empty(m)
    if not solve_spd(schur, b, lam):
        return False
    residual = np.empty(m)
    for attempt in range(2):
        for j in range(n):
            s = 0.0
            for i in range(m):
                s += scaled[i, j] * lam[i]
            out[j] = s
        worst = 0.0
        for i in range(m):
            s = -b[i]
            for j in range(n):
                s += A[i, j] * out[j]
            residual[i] = s
            worst = _max_keep_nan(worst, abs(s))
        if worst <= tolerance:       # NaN (kept by _max_keep_nan) fails this test
            return True
        if attempt == 1:
            return False
        correction = np.empty(m)
        if not solve_spd(schur, residual, correction):
            return False
        for i in range(m):
            lam[i] -= correction[i]
    return False


#: Return codes of :func:`contact_correction`.
CORRECTION_FAILED, CORRECTION_HELD, CORRECTION_RELEASED = 0, 1, 2


@njit(cache=True)
def contact_correction(jacobian, error, tolerance, angles, at_upper, at_lower, inverse_weights,
                       out):
    """The Gauss-Newton correction ``out = -dq`` of the contact projection (``J (-dq) =
    error``, weighted least norm), with the joints at a limit (``angles >= at_upper`` or ``<=
    at_lower``) held still, unless the soles cannot be closed without them (``tolerance``: as
    for :func:`least_norm_solution`). Returns CORRECTION_HELD (solved, the joints at a limit
    held, if any), CORRECTION_RELEASED (solved only by moving them too, which may take a joint
    past its limit) or CORRECTION_FAILED (no correction solves the equations)."""
    n = angles.shape[0]
    held = False
    for j in range(n):
        if angles[j] >= at_upper[j] or angles[j] <= at_lower[j]:
            held = True
            break
    if held:
        inverse = inverse_weights.copy()
        for j in range(n):
            if angles[j] >= at_upper[j] or angles[j] <= at_lower[j]:
                inverse[6 + j] = 0.0
        if least_norm_solution(jacobian, error, inverse, tolerance, out):
            return CORRECTION_HELD
    if least_norm_solution(jacobian, error, inverse_weights, tolerance, out):
        return CORRECTION_RELEASED if held else CORRECTION_HELD
    return CORRECTION_FAILED


#: Return codes of :func:`projection_step` (the outcome of one iteration of the projection).
STEP_CONVERGED, STEP_WITHIN_TRIGGER, STEP_OUT_OF_ITERATIONS, STEP_FAILED = 0, 1, 2, 3
STEP_CORRECTED, STEP_CORRECTED_RELEASED = 4, 5


@njit(cache=True)
def projection_step(rotation_left, position_left, rotation_right, position_right,
                    joint_jacobians, com_jacobian, support, fold_column, fold_multiplier,
                    first_sole, goal_rotations, goal_positions, converged_tol, trigger, last,
                    equality_tol, q, at_upper, at_lower, inverse_weights, jacobians, error,
                    minus_dq, placements, corrected_q):
    """One iteration of the contact projection (``contacts.ContactProjector.project``), after
    the forward pass at ``q``: the soles' placements (:func:`read_sole_placements` into
    ``placements``), the pose errors of the held soles (``goal_rotations`` ``(k, 3, 3)``,
    ``goal_positions`` ``(k, 3)``, the soles ``first_sole .. first_sole + k - 1``;
    :func:`sole_pose_error` into ``error``), and unless they are below ``converged_tol`` (or
    ``trigger``), or this is the ``last`` iteration, the correction: the soles' Jacobians
    (:func:`sole_and_com_jacobians` into ``jacobians`` ``(12, nv)``), the Gauss-Newton step
    (:func:`contact_correction`, tolerance ``equality_tol (1 + max |error|)``, into
    ``minus_dq``) and the corrected configuration (``corrected_q = q (-) minus_dq``). The same
    calls as the projection made one by one, in the same order.

    Returns ``(code, largest)``: one of STEP_* and ``max |error|``.
    """
    read_sole_placements(rotation_left, position_left, rotation_right, position_right,
                         placements)
    k = goal_positions.shape[0]
    sole_error = error[:6 * k]
    largest = sole_pose_error(placements[first_sole:first_sole + k], goal_rotations,
                              goal_positions, sole_error)
    if largest < converged_tol:
        return STEP_CONVERGED, largest
    if largest < trigger:
        return STEP_WITHIN_TRIGGER, largest
    if last:
        return STEP_OUT_OF_ITERATIONS, largest
    sole_and_com_jacobians(joint_jacobians, com_jacobian, placements, support, fold_column,
                           fold_multiplier, False, jacobians)
    code = contact_correction(jacobians[6 * first_sole:6 * (first_sole + k)], sole_error,
                              equality_tol * (1.0 + largest), q[7:], at_upper, at_lower,
                              inverse_weights, minus_dq)
    if code == CORRECTION_FAILED:
        return STEP_FAILED, largest
    integrate_configuration(q, minus_dq, -1.0, corrected_q)
    return (STEP_CORRECTED_RELEASED if code == CORRECTION_RELEASED else STEP_CORRECTED), largest


# ------------------------------------------------------------------------ the simulation loop


@njit(cache=True)
def tick_target_velocity(values, rates, angles, gain, leg_rule, arms_held, is_leg, leg_hold,
                         is_arm, arm_hold, out):
    """The joints' target velocities of one balancer tick, ``out`` ``(n,)``: the target's rate
    plus the feedback ``gain (target - q)``; then the legs by ``leg_rule`` (0: as the targets;
    1: zero, they do only what the tasks need; 2: held, ``gain (leg_hold - q)``) and, with
    ``arms_held``, the arms held at ``arm_hold``.
    """
    for j in range(angles.shape[0]):
        if is_leg[j] and leg_rule != 0:
            out[j] = 0.0 if leg_rule == 1 else gain * (leg_hold[j] - angles[j])
        elif is_arm[j] and arms_held:
            out[j] = gain * (arm_hold[j] - angles[j])
        else:
            out[j] = gain * (values[j] - angles[j]) + rates[j]


@njit(cache=True)
def beyond_limits(q, lower, upper):
    """Whether a joint of configuration ``q`` (joints from index 7) is outside ``[lower,
    upper]`` (a NaN angle counts as outside)."""
    for j in range(lower.shape[0]):
        angle = q[7 + j]
        if not (lower[j] <= angle <= upper[j]):
            return True
    return False


@njit(cache=True)
def largest_magnitude(values, index):
    """``max |values[index]|`` (0 for an empty index, NaN if one of them is NaN)."""
    largest = 0.0
    for i in index:
        largest = _max_keep_nan(largest, abs(values[i]))
    return largest


@njit(cache=True)
def point_signed_distance(vertices, normals, offsets, x, y):
    """Signed distance of the point (x, y) to a convex polygon's boundary, > 0 inside (the
    scalar form of ``SupportPolygon.signed_distance``): inside, the least slack of the edge
    lines; outside, the distance to the nearest edge segment. NaN for a NaN point."""
    if x != x or y != y:
        return np.nan
    k = offsets.shape[0]
    inside = np.inf
    for i in range(k):
        inside = min(inside, offsets[i] - (normals[i, 0] * x + normals[i, 1] * y))
    if inside >= 0.0:
        return inside
    nearest = np.inf
    for i in range(k):
        ax, ay = vertices[i, 0], vertices[i, 1]
        j = (i + 1) % k
        bx, by = vertices[j, 0] - ax, vertices[j, 1] - ay
        t = ((x - ax) * bx + (y - ay) * by) / (bx * bx + by * by)
        t = min(max(t, 0.0), 1.0)
        nearest = min(nearest, np.hypot(x - ax - t * bx, y - ay - t * by))
    return -nearest


@njit(cache=True)
def support_tick(values, rates, q, gain, leg_rule, arms_held, is_leg, leg_hold, is_arm,
                 arm_hold, joint_weight, jacobians, placements, com, first_row, swing_side,
                 normals, offsets, margin, dt, upper_over_dt, lower_over_dt, velocity_limit,
                 inverse_weights, eq_rhs, lam_start, working_start, max_solves, equality_tol,
                 feasibility_tol, multiplier_tol, chain, linear, lower, upper, ineq_rows,
                 ineq_rhs, z, y, lam, working, next_q):
    """One balancer tick of a mode with no task of its own (double or single support, walking:
    most ticks of a session), compiled whole: the joints' target velocities
    (:func:`tick_target_velocity`), the QP that ``balance.build_qp`` assembles from the
    imitation tasks and the constraints of the soles held (cost ``joint_weight/2 |v_j -
    target|^2`` plus the base's weight: linear term ``-joint_weight * target`` on the joints, 0
    on the base; equality rows: the held soles' Jacobians, ``jacobians[first_row:first_row + m]
    v = eq_rhs``; bounds: :func:`joint_velocity_bounds`; inequality rows: with a sole swinging
    (``swing_side`` 0 left, 1 right, -1 none) its :func:`ground_row` first, then
    :func:`com_polygon_rows`), its first solve as ``balance.solve_qp`` makes it
    (:func:`dual_solve` from ``lam_start`` and ``working_start``, within ``max_solves``), the
    integration (:func:`integrate_configuration`) and the tick's two tests: whether the COM's
    projection is outside the polygon (:func:`least_slack` < 0) and whether v moved a sole chain
    (``max |v[chain]| dt > 1e-7``). The same functions as the assembled path, in the same order,
    on the same arrays: the same numbers to the last bit.

    Writes the QP's ``linear``, ``lower``, ``upper`` ``(nv,)``, ``ineq_rows`` ``(p, nv)`` and
    ``ineq_rhs`` ``(p,)``, the solver's ``z``, ``y``, ``lam`` and ``working`` (as
    :func:`dual_solve`'s) and the integrated ``next_q`` (arrays the caller makes: numba's own
    arrays cost microseconds each to hand back to Python). Returns ``(code, n_working, solves,
    outside, moved_chain)``; ``code`` as :func:`dual_solve`'s (DUAL_FAILED: the caller goes on as
    ``solve_qp`` does, from a restart; ``next_q`` and ``moved_chain`` are then not set).
    """
    target = np.empty(values.shape[0])
    tick_target_velocity(values, rates, q[7:], gain, leg_rule, arms_held, is_leg, leg_hold,
                         is_arm, arm_hold, target)
    linear[:] = 0.0
    scaled_into(linear, 6, target, -joint_weight)
    joint_velocity_bounds(q, dt, upper_over_dt, lower_over_dt, velocity_limit, lower, upper)
    row = 0
    if swing_side >= 0:
        ground_row(jacobians, placements, swing_side, dt, ineq_rows[:1], ineq_rhs[:1])
        row = 1
    com_polygon_rows(normals, offsets, com, jacobians, margin, dt, ineq_rows[row:],
                     ineq_rhs[row:])
    outside = least_slack(normals, offsets, com) < 0.0
    code, n_working, solves = dual_solve(
        jacobians[first_row:first_row + eq_rhs.shape[0]], eq_rhs, ineq_rows, ineq_rhs,
        inverse_weights, lower, upper, linear, lam_start, working_start, equality_tol,
        max_solves, feasibility_tol, multiplier_tol, z, y, lam, working)
    moved_chain = False
    if code != DUAL_FAILED:
        integrate_configuration(q, z, dt, next_q)
        moved_chain = largest_magnitude(z, chain) * dt > 1e-7
    return code, n_working, solves, outside, moved_chain


# ------------------------------------------------------------------------------- warming up

_warm = False


def warm_up() -> None:
    """Compile every kernel (or load it from numba's cache) for the argument types the
    balancer passes, on tiny inputs: the simulation calls this before its timed loop, so that
    no step's measured time includes a compilation. Once per process.

    The types: C-contiguous float64 arrays (some read-only: the layouts' weights, the contact
    rows' zero right-hand side), Fortran-ordered views of Pinocchio's memory (rotations, joint
    and COM Jacobians), int64 index arrays, bool masks, float and int scalars.
    """
    global _warm
    if _warm:
        return
    zeros, ones = np.zeros, np.ones
    n, nv, nq = 1, 7, 8

    def readonly(array):
        array.flags.writeable = False
        return array

    for rhs in (readonly(zeros(1)), zeros(1)):
        dual_solve(ones((1, nv)), rhs, ones((1, nv)), zeros(1), readonly(ones(nv)),
                   np.full(nv, -1.0), ones(nv), zeros(nv), zeros(1), zeros(0, dtype=np.int64),
                   1e-9, 1, 1e-10, 1e-9, zeros(nv), zeros(nv), zeros(2),
                   zeros(1, dtype=np.int64))
    rotation = np.asfortranarray(np.eye(3))
    placements = zeros((2, 4, 4))
    read_sole_placements(rotation, zeros(3), rotation, zeros(3), placements)
    sole_kinematics(rotation, zeros(3), rotation, zeros(3), np.asfortranarray(zeros((6, nv))),
                    np.asfortranarray(zeros((3, nv))), zeros((2, nv), dtype=np.bool_),
                    zeros(nv, dtype=np.int64), ones(nv), placements, zeros((15, nv)))
    for with_com, rows in ((False, 12), (True, 15)):
        sole_and_com_jacobians(np.asfortranarray(zeros((6, nv))),
                               np.asfortranarray(zeros((3, nv))), placements,
                               zeros((2, nv), dtype=np.bool_), zeros(nv, dtype=np.int64),
                               ones(nv), with_com, zeros((rows, nv)))
    joint_velocity_bounds(zeros(nq), 0.02, zeros(n), zeros(n), ones(n), zeros(nv), zeros(nv))
    com_polygon_rows(zeros((3, 2)), zeros(3), zeros(3), zeros((15, nv)), 0.01, 0.02,
                     zeros((3, nv)), zeros(3))
    ground_row(zeros((15, nv)), placements, 1, 0.02, zeros((1, nv)), zeros(1))
    least_slack(zeros((3, 2)), zeros(3), zeros(3))
    scaled_into(zeros(nv), 6, zeros(n), -1.0)
    q = zeros(nq)
    q[6] = 1.0
    integrate_configuration(q, zeros(nv), 0.02, zeros(nq))
    sole_pose_error(placements[:1], np.tile(np.eye(3), (1, 1, 1)), zeros((1, 3)), zeros(6))
    contact_correction(np.eye(6, nv), zeros(6), 1e-9, zeros(n), ones(n), -ones(n), ones(nv),
                       zeros(nv))
    least_norm_solution(np.eye(6, nv), zeros(6), ones(nv), 1e-9, zeros(nv))
    mask = zeros(n, dtype=np.bool_)
    tick_target_velocity(zeros(n), zeros(n), zeros(n), 1.0, 0, False, mask, zeros(n), mask,
                         zeros(n), zeros(n))
    largest_magnitude(zeros(nv), zeros(1, dtype=np.intp))
    beyond_limits(zeros(nq), zeros(n), ones(n))
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    point_signed_distance(square, square, zeros(4), 0.5, 0.5)
    for first_row, swing, p in ((0, -1, 4), (6, 0, 5)):
        support_tick(zeros(n), zeros(n), q, 1.0, 0, False, mask, zeros(n), mask, zeros(n), 1.0,
                     zeros((15, nv)), placements, zeros(3), first_row, swing, square, zeros(4),
                     0.01, 0.02, zeros(n), zeros(n), ones(n), readonly(ones(nv)),
                     readonly(zeros(12 - first_row)), zeros(12 - first_row),
                     zeros(0, dtype=np.int64), 1, 1e-9, 1e-10, 1e-9, zeros(1, dtype=np.intp),
                     zeros(nv), zeros(nv), zeros(nv), zeros((p, nv)), zeros(p), zeros(nv),
                     zeros(nv), zeros(12 - first_row + p), zeros(p, dtype=np.int64), zeros(nq))
    for first, k in ((0, 2), (1, 1)):
        projection_step(rotation, zeros(3), rotation, zeros(3),
                        np.asfortranarray(zeros((6, nv))), np.asfortranarray(zeros((3, nv))),
                        zeros((2, nv), dtype=np.bool_), zeros(nv, dtype=np.int64), ones(nv),
                        first, np.tile(np.eye(3), (k, 1, 1)), zeros((k, 3)), 1e-7, 1e-5,
                        False, 1e-9, q, ones(n), -ones(n), ones(nv), zeros((12, nv)),
                        zeros(12), zeros(nv), zeros((2, 4, 4)), zeros(nq))
    _warm = True
