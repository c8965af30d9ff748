"""GA-LVVJ's per-frame arithmetic, compiled (numba): one step per Kinect frame, with state.

Every frame of a session goes through :func:`galvvj_step`: the torso template (the torso's
near-rigidity, below), the torso segment frames, the shoulder, elbow, hip and knee angles with
their conditioning, the continuity blend of :mod:`imitate_eval.continuity` and the child link
frames, the head pitch. The batch path (:func:`galvvj_batch`, called by
``mapping.galvvj_angles``) and the per-frame mapper (``mapping.FrameMapper``) run the same step,
so they agree to the last bit. The formulas and their derivation are those of
``docs/mapping.md``; this module only says how they are computed.

Vectors are tuples of three floats and frames tuples of three axes (x, y, z), in camera
coordinates: no array is allocated in a step, which at a few hundred floating-point operations a
frame is what decides its cost.

The torso template (``[mapping] temporal_filter = "torso-template"``). Kinect's error on the
torso points is mostly slow (``docs/noise.md``): a few millimetres that drift over half a second,
which no filter removes without lag, and which tilts GA-LVVJ's short torso vectors (SpineBase to
a hip is 7-10 cm). But the torso is two nearly rigid bodies, the upper one (SpineMid,
SpineShoulder, the shoulders, Neck) and the lower one (SpineBase, SpineMid, the hips): each is
fitted in every frame, by least squares over all its points, to a template of its own shape that
is averaged over ``template_tau_s`` (the shape changes far more slowly than the error), and the
torso frames are built from the fitted points. A rigid motion of either body is followed without
lag; a point that leaps more than ``outlier_m`` off the fit is left out of it; a missing point is
put where the template has it. The limb vectors themselves stay the measured ones.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .continuity import blend, conditioning_weight, next_target
from .kernel_views import as_rows, borrowed
from .skeleton import JOINT_INDEX


def _compiled(**options):
    """numba's njit, cached, with numpy's float semantics (x / 0 is inf or nan, not an
    exception: a degenerate vector is caught by the tests around it, not by a raise)."""
    return njit(cache=True, error_model="numpy", **options)

# Kinect joints (SDK order), as compile-time constants.
SPINE_BASE = JOINT_INDEX["SpineBase"]
SPINE_MID = JOINT_INDEX["SpineMid"]
SPINE_SHOULDER = JOINT_INDEX["SpineShoulder"]
NECK = JOINT_INDEX["Neck"]
HEAD = JOINT_INDEX["Head"]
SHOULDER = (JOINT_INDEX["ShoulderLeft"], JOINT_INDEX["ShoulderRight"])
ELBOW = (JOINT_INDEX["ElbowLeft"], JOINT_INDEX["ElbowRight"])
WRIST = (JOINT_INDEX["WristLeft"], JOINT_INDEX["WristRight"])
HIP = (JOINT_INDEX["HipLeft"], JOINT_INDEX["HipRight"])
KNEE = (JOINT_INDEX["KneeLeft"], JOINT_INDEX["KneeRight"])
ANKLE = (JOINT_INDEX["AnkleLeft"], JOINT_INDEX["AnkleRight"])

#: The two rigid bodies of the torso template (Kinect joint indices). In both, points 2 and 3
#: are the left and right ends of the lateral line and points 1 and 0 the top and bottom of the
#: spine piece: together they give the body's normal.
UPPER_BODY = np.array([SPINE_MID, SPINE_SHOULDER, SHOULDER[0], SHOULDER[1], NECK])
LOWER_BODY = np.array([SPINE_BASE, SPINE_MID, HIP[0], HIP[1]])
#: The whole torso as one rigid body (the bend shrinkage's long baselines), and where each
#: point of the two bodies sits in it.
WHOLE_BODY = np.array([SPINE_BASE, SPINE_SHOULDER, SHOULDER[0], SHOULDER[1], SPINE_MID, NECK,
                       HIP[0], HIP[1]])
UPPER_IN_WHOLE = np.array([4, 1, 2, 3, 5])
LOWER_IN_WHOLE = np.array([0, 4, 6, 7])
BODY_BOTTOM, BODY_TOP, BODY_LEFT, BODY_RIGHT = 0, 1, 2, 3
#: Below this point variance (m^2: 1 um of residual) the points are taken as noise-free and
#: no bend is shrunk (an ideal skeleton maps exactly).
SHRINK_MIN_VARIANCE_M2 = 1e-12
#: Distance of the virtual normal point from the body's centroid (m): the size of a body.
NORMAL_POINT_M = 0.15

#: Torso variants, as codes.
SEGMENTED, SINGLE, WORLD = 0, 1, 2
#: Kinect points per frame.
N_POINTS = len(JOINT_INDEX)

#: Canonical joints of the output, in ``mapping.CANONICAL_JOINTS`` order: per side the shoulder
#: pitch and roll, elbow yaw and roll, wrist yaw, hand, (left only) hip yaw-pitch, hip roll and
#: pitch, knee, ankle pitch and roll; then HeadYaw, HeadPitch.
N_CANONICAL = 25
_SIDE_BASE = (0, 12)                  # first canonical index of each side
_SHOULDER_PITCH, _SHOULDER_ROLL, _ELBOW_YAW, _ELBOW_ROLL = 0, 1, 2, 3
_HIP_ROLL = (7, 6)                    # per side: the right side has no HipYawPitch column
HEAD_PITCH = 24

#: Frames written per step, in ``mapping._FRAME_KEYS`` order.
N_FRAMES = 9
_LEFT_UPPER, _RIGHT_UPPER, _LEFT_LOWER, _RIGHT_LOWER, _HEAD_FRAME = 0, 1, 2, 3, 4
_UPPER_ARM = (5, 6)
_THIGH = (7, 8)

#: Parameters (``params`` array of :func:`galvvj_step`), by position.
P_DEGENERATE, P_ILL, P_WELL, P_HYPEREXTENSION, P_TEMPLATE, P_TAU, P_OUTLIER, P_SHRINK = range(8)
P_LIMB, P_LIMB_TAU, P_LIMB_OUTLIER, P_LIMB_ANCHOR, P_LEG_PLANE = range(8, 13)
P_ARM_SHRINK, P_ARM_SHRINK_TAU, P_ARM_SHRINK_MAX_SD = 13, 14, 15
N_PARAMS = 16

TRIVIAL_M = 1e-12        # a link shorter than this is missing
NAN = math.nan

# State layout (``state`` array), by offset.
S_LAST = 0                             # the canonical angles of the frame before (25)
S_WORLD = 25                           # world frame: set flag, then x, y, z axes (1 + 9)
# A template: set flag, frames fitted, time of the last fit, R (9), then the shape (3 per point).
S_UPPER = 35
S_LOWER = S_UPPER + 12 + 3 * len(UPPER_BODY)
S_WHOLE = S_LOWER + 12 + 3 * len(LOWER_BODY)
# The bend shrinkage: frames, time of the last, the points' variance, then per body (upper,
# lower) the running mean and variance of its bend (3 + 3).
S_BEND = S_WHOLE + 12 + 3 * len(WHOLE_BODY)
# The limb chains (left arm, right arm, left leg, right leg): frames, time of the last, the
# running lengths of the two bones, their lengths in the last plausible frame.
S_LIMB = S_BEND + 15
LIMB_STATE = 6
# The arm shrinkage (left arm, right arm): time of the last update, the two bones' running
# lengths before it, their lengths' robust running variance, then per bone the running mean
# (3) and variance (3) of its direction in the upper-torso frame and the running mean of its
# noise variance (1).
S_ARM_SHRINK = S_LIMB + 4 * LIMB_STATE
ARM_SHRINK_STATE = 5 + 2 * 7
STATE_SIZE = S_ARM_SHRINK + 2 * ARM_SHRINK_STATE


def initial_state(initial_angles: np.ndarray) -> np.ndarray:
    """A fresh state whose previous angles are ``initial_angles`` (canonical order)."""
    state = np.zeros(STATE_SIZE)
    state[S_LAST:S_LAST + N_CANONICAL] = initial_angles
    return state


# --------------------------------------------------------------------------------------------
# Vectors and frames (tuples)

@_compiled(inline="always")
def _v(p, j):
    return (p[j, 0], p[j, 1], p[j, 2])


@_compiled(inline="always")
def _sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


@_compiled(inline="always")
def _add(a, b):
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


@_compiled(inline="always")
def _mul(a, s):
    return (a[0] * s, a[1] * s, a[2] * s)


@_compiled(inline="always")
def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@_compiled(inline="always")
def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


@_compiled(inline="always")
def _norm(a):
    return math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])


@_compiled(inline="always")
def _combo(frame, c):
    """``frame @ c``: the axes weighted by the components ``c``."""
    x, y, z = frame
    return (x[0] * c[0] + y[0] * c[1] + z[0] * c[2],
            x[1] * c[0] + y[1] * c[1] + z[1] * c[2],
            x[2] * c[0] + y[2] * c[1] + z[2] * c[2])


_NAN3 = (NAN, NAN, NAN)
_NAN_FRAME = (_NAN3, _NAN3, _NAN3)


@_compiled(inline="always")
def _finite3(a):
    return math.isfinite(a[0]) and math.isfinite(a[1]) and math.isfinite(a[2])


@_compiled()
def _torso_frame(z_vec, side_vec, sign, ds):
    """``z = unit(z_vec)``, ``x = unit(sign * side_vec x z_vec)``, ``y = z x x``; NaN where the
    cross product is shorter than ``ds`` times the product of the lengths (or a point is
    missing)."""
    normal = _cross(side_vec, z_vec)
    normal_norm = _norm(normal)
    z_norm = _norm(z_vec)
    if not (normal_norm > ds * _norm(side_vec) * z_norm and normal_norm > 0.0):
        return _NAN_FRAME
    x = _mul(normal, sign / normal_norm)
    z = _mul(z_vec, 1.0 / z_norm)
    return (x, _cross(z, x), z)


# --------------------------------------------------------------------------------------------
# The torso template

@_compiled(inline="always")
def _row(T, a):
    return (T[a, 0], T[a, 1], T[a, 2])


@_compiled(inline="always")
def _rotate(R, a):
    return (R[0] * a[0] + R[1] * a[1] + R[2] * a[2], R[3] * a[0] + R[4] * a[1] + R[5] * a[2],
            R[6] * a[0] + R[7] * a[1] + R[8] * a[2])


@_compiled(inline="always")
def _rotate_back(R, a):
    return (R[0] * a[0] + R[3] * a[1] + R[6] * a[2], R[1] * a[0] + R[4] * a[1] + R[7] * a[2],
            R[2] * a[0] + R[5] * a[1] + R[8] * a[2])


@_compiled()
def _kabsch_svd(p, body, T, use, cP, cT, R):
    """The least-squares rotation by SVD (Kabsch), where Horn's quaternion is ill-determined
    (:func:`_horn_rotation`: a turn of more than 120 degrees since the last frame, or no
    cross-covariance)."""
    H = np.zeros((3, 3))
    for a in range(len(body)):
        if use & (1 << a):
            for i in range(3):
                for j in range(3):
                    H[i, j] += (T[a, i] - cT[i]) * (p[body[a], j] - cP[j])
    U, _, Vt = np.linalg.svd(H)
    D = np.eye(3)
    if np.linalg.det(Vt.T @ U.T) < 0.0:
        D[2, 2] = -1.0
    M = Vt.T @ D @ U.T
    for i in range(3):
        for j in range(3):
            R[3 * i + j] = M[i, j]


#: Newton's iteration on the quartic stops once a step is below this fraction of the root: the
#: convergence is quadratic, so the root is then exact to rounding.
HORN_DONE = 1e-11
#: The quaternion's scalar part below which the rotation is left to the SVD: the first column
#: of the adjugate is that part times the quaternion, and loses precision as it vanishes (the
#: warm start keeps it near 1: it is cos(theta / 2) of the turn since the last frame).
HORN_MIN_W = 0.5


@_compiled()
def _horn_rotation(m, R):
    """The rotation nearest the 3x3 matrix ``m`` (a row-major 9-tuple, ``sum b t^T`` of
    ``b ~ R t``), into ``R``: the unit quaternion of the largest eigenvalue of Horn's symmetric
    4x4 matrix K (Horn 1987), that eigenvalue by Newton's iteration on K's characteristic
    polynomial (Theobald 2005, "QCP"), the quaternion from the first column of
    adj(K - lambda I). The same rotation as the polar factor, proper by construction. False
    where the eigenvector is ill-determined (then SVD decides)."""
    sxx, syx, szx, sxy, syy, szy, sxz, syz, szz = m       # Horn's S = sum t b^T = m^T
    k00, k11 = sxx + syy + szz, sxx - syy - szz
    k22, k33 = syy - sxx - szz, szz - sxx - syy
    k01, k02, k03 = syz - szy, szx - sxz, sxy - syx
    k12, k13, k23 = sxy + syx, szx + sxz, syz + szy
    # P(x) = x^4 + c2 x^2 + c1 x + c0 (K is traceless): c2 = -2 |S|^2, c1 = -8 det S, c0 = det K.
    f2 = (sxx * sxx + sxy * sxy + sxz * sxz + syx * syx + syy * syy + syz * syz + szx * szx
          + szy * szy + szz * szz)
    c2 = -2.0 * f2
    c1 = -8.0 * (sxx * (syy * szz - syz * szy) - sxy * (syx * szz - syz * szx)
                 + sxz * (syx * szy - syy * szx))
    a0, a1, a2 = k00 * k11 - k01 * k01, k00 * k12 - k02 * k01, k00 * k13 - k03 * k01
    a3, a4, a5 = k01 * k12 - k02 * k11, k01 * k13 - k03 * k11, k02 * k13 - k03 * k12
    b5, b4, b3 = k22 * k33 - k23 * k23, k12 * k33 - k13 * k23, k12 * k23 - k13 * k22
    b2, b1, b0 = k02 * k33 - k03 * k23, k02 * k23 - k03 * k22, k02 * k13 - k03 * k12
    c0 = a0 * b5 - a1 * b4 + a2 * b3 + a3 * b2 - a4 * b1 + a5 * b0
    # The largest root is the sum of the singular values (the last one signed by det S):
    # at most sqrt(3 |S|^2), and at least tr S = tr(I^T m) (the rotation I is one candidate).
    # P is convex where x^2 > |S|^2 / 3, which holds at and above the largest root (at least
    # the largest singular value), so from the upper bound Newton's iteration falls
    # monotonically. The warm-started m is a small turn of a symmetric matrix, whose trace is
    # within the turn's square of the root: where the trace is positive, P convex from there
    # on, negative and rising, P has one root above it (the largest: the trace is a lower
    # bound), the first step lands just above it by convexity, and two or three steps
    # finish instead of five to eight.
    x = math.sqrt(3.0 * f2)
    trace = sxx + syy + szz
    t2 = trace * trace
    if (trace > 0.0 and 3.0 * t2 > f2 and (t2 + c2) * t2 + c1 * trace + c0 < 0.0
            and (4.0 * t2 + 2.0 * c2) * trace + c1 > 0.0):
        x = trace
    slope = 0.0
    for _ in range(50):
        x2 = x * x
        slope = (4.0 * x2 + 2.0 * c2) * x + c1
        step = ((x2 + c2) * x2 + c1 * x + c0) / slope
        x -= step
        if not abs(step) > HORN_DONE * x:
            break
    # adj(K - x I) = -P'(x) q q^T at the root: its first column is -P'(x) w q.
    d1, d2, d3 = k11 - x, k22 - x, k33 - x
    m23 = d2 * d3 - k23 * k23
    m13 = k12 * d3 - k23 * k13
    m12 = k12 * k23 - d2 * k13
    w = d1 * m23 - k12 * m13 + k13 * m12
    qx = -(k01 * m23 - k12 * (k02 * d3 - k23 * k03) + k13 * (k02 * k23 - d2 * k03))
    qy = k01 * m13 - d1 * (k02 * d3 - k23 * k03) + k13 * (k02 * k13 - k12 * k03)
    qz = -(k01 * m12 - d1 * (k02 * k23 - d2 * k03) + k12 * (k02 * k13 - k12 * k03))
    n2 = w * w + qx * qx + qy * qy + qz * qz
    if not (n2 > HORN_MIN_W * HORN_MIN_W * slope * slope and n2 > 1e-300):
        return False
    s = 1.0 / math.sqrt(n2)
    w, qx, qy, qz = w * s, qx * s, qy * s, qz * s
    ww, xx, yy, zz = w * w, qx * qx, qy * qy, qz * qz
    xy, xz, yz, wx, wy, wz = qx * qy, qx * qz, qy * qz, w * qx, w * qy, w * qz
    R[0], R[1], R[2] = ww + xx - yy - zz, 2.0 * (xy - wz), 2.0 * (xz + wy)
    R[3], R[4], R[5] = 2.0 * (xy + wz), ww - xx + yy - zz, 2.0 * (yz - wx)
    R[6], R[7], R[8] = 2.0 * (xz - wy), 2.0 * (yz + wx), ww - xx - yy + zz
    return True


@_compiled(inline="always")
def _fit(p, body, T, use, R):
    """Fit rotation ``R`` (in place) and the centroids: ``p_i - cP ~ R (T_i - cT)`` over the
    points whose bits are set in ``use`` (least squares: the rotation nearest the
    cross-covariance, Kabsch's problem). Returns (cP, cT, worst point, its residual, the sum of
    squared residuals, ok)."""
    k = len(body)
    count = 0
    cP = (0.0, 0.0, 0.0)
    cT = (0.0, 0.0, 0.0)
    for a in range(k):
        if use & (1 << a):
            count += 1
            cP = _add(cP, _v(p, body[a]))
            cT = _add(cT, _row(T, a))
    if count < 3:
        return cP, cT, -1, 0.0, 0.0, False
    cP = _mul(cP, 1.0 / count)
    cT = _mul(cT, 1.0 / count)
    m0 = m1 = m2 = m3 = m4 = m5 = m6 = m7 = m8 = 0.0   # sum of (p_i - cP) (T_i - cT)^T
    for a in range(k):
        if use & (1 << a):
            b = _sub(_v(p, body[a]), cP)
            t = _sub(_row(T, a), cT)
            m0 += b[0] * t[0]
            m1 += b[0] * t[1]
            m2 += b[0] * t[2]
            m3 += b[1] * t[0]
            m4 += b[1] * t[1]
            m5 += b[1] * t[2]
            m6 += b[2] * t[0]
            m7 += b[2] * t[1]
            m8 += b[2] * t[2]
    # Each torso body is nearly flat (spine and shoulder or hip line in the frontal plane), so
    # the cross-covariance is nearly of rank 2 and noise can flip its determinant. A virtual
    # point along the body's normal (lateral x vertical, which turns with the body) makes it
    # full: the same rotation, found without an SVD.
    axes = (1 << BODY_LEFT) | (1 << BODY_RIGHT) | (1 << BODY_TOP) | (1 << BODY_BOTTOM)
    if use & axes == axes:
        bn = _cross(_sub(_v(p, body[BODY_LEFT]), _v(p, body[BODY_RIGHT])),
                    _sub(_v(p, body[BODY_TOP]), _v(p, body[BODY_BOTTOM])))
        tn = _cross(_sub(_row(T, BODY_LEFT), _row(T, BODY_RIGHT)),
                    _sub(_row(T, BODY_TOP), _row(T, BODY_BOTTOM)))
        bl, tl = _norm(bn), _norm(tn)
        if bl > 0.0 and tl > 0.0:
            s = NORMAL_POINT_M * NORMAL_POINT_M / (bl * tl)
            m0 += s * bn[0] * tn[0]
            m1 += s * bn[0] * tn[1]
            m2 += s * bn[0] * tn[2]
            m3 += s * bn[1] * tn[0]
            m4 += s * bn[1] * tn[1]
            m5 += s * bn[1] * tn[2]
            m6 += s * bn[2] * tn[0]
            m7 += s * bn[2] * tn[1]
            m8 += s * bn[2] * tn[2]
    # Warm start: the rotation nearest R0^T M is R0^T times the one nearest M, and with R0 the
    # last frame's rotation it is a small turn: its quaternion's scalar part is near 1 (the
    # adjugate's first column decides it to rounding) and the trace starts Newton's iteration
    # next to the root.
    r0 = (R[0], R[1], R[2], R[3], R[4], R[5], R[6], R[7], R[8])
    near = _mat3((r0[0], r0[3], r0[6], r0[1], r0[4], r0[7], r0[2], r0[5], r0[8]),
                 (m0, m1, m2, m3, m4, m5, m6, m7, m8))
    if _horn_rotation(near, R):
        turned = _mat3(r0, (R[0], R[1], R[2], R[3], R[4], R[5], R[6], R[7], R[8]))
        for i in range(9):
            R[i] = turned[i]
    else:
        _kabsch_svd(p, body, T, use, cP, cT, R)
    worst, worst_r, ss = -1, 0.0, 0.0
    for a in range(k):
        if use & (1 << a):
            arm = _rotate(R, _sub(_row(T, a), cT))
            res = _sub(_sub(_v(p, body[a]), cP), arm)
            r2 = _dot(res, res)
            ss += r2
            if r2 > worst_r:
                worst, worst_r = a, r2
    return cP, cT, worst, math.sqrt(worst_r), ss, True


@_compiled()
def _template_fit(p, body, outlier_m, st):
    """Fit one rigid body's template to the frame (its state slice ``st``; the rotation into
    ``st[3:12]``). Returns (fitted, points used (bits), cP, cT, sum of squared residuals)."""
    k = len(body)
    present = 0
    for a in range(k):
        if _finite3(_v(p, body[a])):
            present |= 1 << a
    zero = (0.0, 0.0, 0.0)
    if st[0] == 0.0:
        return False, present, zero, zero, 0.0
    T = as_rows(st[12:12 + 3 * k], k, 3)
    R = st[3:12]
    use = present
    cP, cT, worst, worst_r, ss, ok = _fit(p, body, T, use, R)
    count = 0
    for a in range(k):
        if use & (1 << a):
            count += 1
    if ok and worst_r > outlier_m and count >= 4:
        use &= ~(1 << worst)        # a leaping point: fitted again without it
        cP, cT, worst, worst_r, ss, ok = _fit(p, body, T, use, R)
    return ok, use, cP, cT, ss


@_compiled(inline="always")
def _template_update(p, body, t, tau_s, st, fitted, use, cP):
    """The template's shape follows the fitted body slowly: a running mean at first, then an
    exponential memory of ``tau_s``; it starts from the first frame with every point."""
    k = len(body)
    T = as_rows(st[12:12 + 3 * k], k, 3)
    if st[0] == 0.0:
        if use == (1 << k) - 1:
            st[0], st[1], st[2] = 1.0, 0.0, t
            for i in range(9):
                st[3 + i] = 1.0 if i % 4 == 0 else 0.0
            for a in range(k):
                for i in range(3):
                    T[a, i] = p[body[a], i]
        return
    if not fitted:
        return
    R = st[3:12]
    cT = (0.0, 0.0, 0.0)
    count = 0
    for a in range(k):
        if use & (1 << a):
            count += 1
            cT = _add(cT, _row(T, a))
    cT = _mul(cT, 1.0 / count)
    dt = max(t - st[2], 0.0)
    st[1] += 1.0
    st[2] = t
    beta = max(dt / (tau_s + dt), 1.0 / (st[1] + 1.0))
    for a in range(k):
        if use & (1 << a):
            local = _add(_rotate_back(R, _sub(_v(p, body[a]), cP)), cT)
            for i in range(3):
                T[a, i] += beta * (local[i] - T[a, i])


@_compiled(inline="always")
def _inertia(T, k, use, cT):
    """``sum (|r|^2 I - r r^T)`` of the template points ``r = T_a - cT`` in ``use``, as
    (xx, yy, zz, xy, xz, yz)."""
    xx = yy = zz = xy = xz = yz = 0.0
    for a in range(k):
        if use & (1 << a):
            r = _sub(_row(T, a), cT)
            xx += r[1] * r[1] + r[2] * r[2]
            yy += r[0] * r[0] + r[2] * r[2]
            zz += r[0] * r[0] + r[1] * r[1]
            xy -= r[0] * r[1]
            xz -= r[0] * r[2]
            yz -= r[1] * r[2]
    return xx, yy, zz, xy, xz, yz


@_compiled(inline="always")
def _inverse_sym(s):
    """Inverse of the symmetric 3x3 (xx, yy, zz, xy, xz, yz), as a row-major 9-tuple."""
    xx, yy, zz, xy, xz, yz = s
    c00, c11, c22 = yy * zz - yz * yz, xx * zz - xz * xz, xx * yy - xy * xy
    c01, c02, c12 = xz * yz - xy * zz, xy * yz - xz * yy, xy * xz - xx * yz
    det = xx * c00 + xy * c01 + xz * c02
    f = 1.0 / det
    return (c00 * f, c01 * f, c02 * f, c01 * f, c11 * f, c12 * f, c02 * f, c12 * f, c22 * f)


@_compiled(inline="always")
def _mat3(A, B):
    """Row-major 3x3 product of 9-tuples."""
    return (A[0] * B[0] + A[1] * B[3] + A[2] * B[6], A[0] * B[1] + A[1] * B[4] + A[2] * B[7],
            A[0] * B[2] + A[1] * B[5] + A[2] * B[8],
            A[3] * B[0] + A[4] * B[3] + A[5] * B[6], A[3] * B[1] + A[4] * B[4] + A[5] * B[7],
            A[3] * B[2] + A[4] * B[5] + A[5] * B[8],
            A[6] * B[0] + A[7] * B[3] + A[8] * B[6], A[6] * B[1] + A[7] * B[4] + A[8] * B[7],
            A[6] * B[2] + A[7] * B[5] + A[8] * B[8])


@_compiled(inline="always")
def _log_rotation(R):
    """Rotation vector of the row-major rotation 9-tuple ``R``."""
    w = (R[7] - R[5], R[2] - R[6], R[3] - R[1])
    s = 0.5 * _norm(w)
    angle = math.atan2(s, 0.5 * (R[0] + R[4] + R[8] - 1.0))
    return _mul(w, 0.5 * angle / s if s > 1e-12 else 0.5)


@_compiled(inline="always")
def _exp_rotation(b):
    """Row-major rotation 9-tuple of the rotation vector ``b`` (Rodrigues)."""
    angle = _norm(b)
    if angle < 1e-12:
        return (1.0, -b[2], b[1], b[2], 1.0, -b[0], -b[1], b[0], 1.0)
    x, y, z = _mul(b, 1.0 / angle)
    c, s = math.cos(angle), math.sin(angle)
    v = 1.0 - c
    return (c + x * x * v, x * y * v - z * s, x * z * v + y * s,
            x * y * v + z * s, c + y * y * v, y * z * v - x * s,
            x * z * v - y * s, y * z * v + x * s, c + z * z * v)


@_compiled()
def _bend_noise(Tb, kb, use_b, cTb, Tw, use_w, cTw, in_whole, iJb, iJw, axes):
    """Variance of a body's bend ``log(R_W^T R_B)`` per unit point variance along each of the
    torso's own ``axes`` (rows, template coordinates): the diagonal of B C B^T, C = Jb^-1 +
    Jw^-1 - Jb^-1 X Jw^-1 - (Jb^-1 X Jw^-1)^T with the inertias J of the two fits and X = sum
    over their shared points of (r_b . r_w) I - r_w r_b^T (the linearised Kabsch fits,
    docs/mapping.md). Axes of the body, not of the template's coordinates (the camera's at the
    first frame), keep the shrinkage independent of where the sensor stands."""
    x0 = x1 = x2 = x3 = x4 = x5 = x6 = x7 = x8 = 0.0
    for a in range(kb):
        wa = in_whole[a]
        if use_b & (1 << a) and use_w & (1 << wa):
            rb = _sub(_row(Tb, a), cTb)
            rw = _sub(_row(Tw, wa), cTw)
            d = _dot(rb, rw)
            x0 += d - rw[0] * rb[0]
            x1 -= rw[0] * rb[1]
            x2 -= rw[0] * rb[2]
            x3 -= rw[1] * rb[0]
            x4 += d - rw[1] * rb[1]
            x5 -= rw[1] * rb[2]
            x6 -= rw[2] * rb[0]
            x7 -= rw[2] * rb[1]
            x8 += d - rw[2] * rb[2]
    M = _mat3(_mat3(iJb, (x0, x1, x2, x3, x4, x5, x6, x7, x8)), iJw)
    C = (iJb[0] + iJw[0] - 2.0 * M[0], iJb[1] + iJw[1] - M[1] - M[3],
         iJb[2] + iJw[2] - M[2] - M[6], iJb[3] + iJw[3] - M[3] - M[1],
         iJb[4] + iJw[4] - 2.0 * M[4], iJb[5] + iJw[5] - M[5] - M[7],
         iJb[6] + iJw[6] - M[6] - M[2], iJb[7] + iJw[7] - M[7] - M[5],
         iJb[8] + iJw[8] - 2.0 * M[8])
    # Per axis of the torso's own frame B (rows): diag(B C B^T) (a tuple: a list would be
    # allocated in every frame).
    return (_quadratic_form(C, axes[0]), _quadratic_form(C, axes[1]),
            _quadratic_form(C, axes[2]))


@_compiled(inline="always")
def _quadratic_form(C, b):
    """``b^T C b`` of the row-major 9-tuple ``C``."""
    cb = (C[0] * b[0] + C[1] * b[1] + C[2] * b[2], C[3] * b[0] + C[4] * b[1] + C[5] * b[2],
          C[6] * b[0] + C[7] * b[1] + C[8] * b[2])
    return _dot(b, cb)


@_compiled(inline="always")
def _body_axes(Tw):
    """The whole torso template's own frame, as rows in template coordinates: forward x =
    lateral x up, lateral (ShoulderRight -> ShoulderLeft) made normal to up, up
    (SpineBase -> SpineShoulder)."""
    up = _sub(_row(Tw, 1), _row(Tw, 0))
    up = _mul(up, 1.0 / _norm(up))
    x = _cross(_sub(_row(Tw, 2), _row(Tw, 3)), up)
    x = _mul(x, 1.0 / _norm(x))
    return (x, _cross(up, x), up)


@_compiled()
def _shrunk_rotation(R_w, R_b, noise, stats, alpha, sigma2, axes):
    """The body's rotation with its bend relative to the whole torso shrunk towards the bend's
    running mean: per axis by S / (S + C), C the bend's noise variance (``noise`` times the
    point variance ``sigma2``) and S = max(running variance - C, 0) the variance of the real
    bend (an empirical-Bayes estimate: where the measured bend varies no more than noise does,
    the whole torso's long baselines decide). Updates the running mean and variance in
    ``stats`` (6) with weight ``alpha``; returns the rotation (row-major 9-tuple)."""
    R_wt = (R_w[0], R_w[3], R_w[6], R_w[1], R_w[4], R_w[7], R_w[2], R_w[5], R_w[8])
    bend_t = _log_rotation(_mat3(R_wt, (R_b[0], R_b[1], R_b[2], R_b[3], R_b[4], R_b[5], R_b[6],
                                        R_b[7], R_b[8])))
    bend = (_dot(axes[0], bend_t), _dot(axes[1], bend_t), _dot(axes[2], bend_t))
    # Per axis (a tuple, not a list: nothing allocated in a frame).
    s0, w0 = _shrunk_axis(bend, noise, stats, alpha, sigma2, 0)
    s1, w1 = _shrunk_axis(bend, noise, stats, alpha, sigma2, 1)
    s2, w2 = _shrunk_axis(bend, noise, stats, alpha, sigma2, 2)
    shrunk = (s0, s1, s2)
    if not (w0 < 1.0 or w1 < 1.0 or w2 < 1.0):
        return (R_b[0], R_b[1], R_b[2], R_b[3], R_b[4], R_b[5], R_b[6], R_b[7], R_b[8])
    back = _add(_add(_mul(axes[0], shrunk[0]), _mul(axes[1], shrunk[1])),
                _mul(axes[2], shrunk[2]))
    return _mat3((R_w[0], R_w[1], R_w[2], R_w[3], R_w[4], R_w[5], R_w[6], R_w[7], R_w[8]),
                 _exp_rotation(back))


@_compiled(inline="always")
def _update_running_stats(stats, i, value, alpha):
    """The exponentially weighted running mean ``stats[i]`` and variance ``stats[3 + i]`` of a
    value, updated with ``value`` and weight ``alpha`` (the bend and arm shrinkages' rule)."""
    e = value - stats[i]
    stats[i] += alpha * e
    stats[3 + i] = (1.0 - alpha) * (stats[3 + i] + alpha * e * e)


@_compiled(inline="always")
def _shrunk_axis(bend, noise, stats, alpha, sigma2, i):
    """One axis of :func:`_shrunk_rotation`: the running mean and variance updated, then
    ``(shrunk bend, its weight)``."""
    _update_running_stats(stats, i, bend[i], alpha)
    c = noise[i] * sigma2
    s = max(stats[3 + i] - c, 0.0)
    w = s / (s + c) if c > 0.0 else 1.0
    return stats[i] + w * (bend[i] - stats[i]), w


@_compiled(inline="always")
def _put_fitted(q, body, T, cP, cT, R):
    for a in range(len(body)):
        f = _add(cP, _rotate(R, _sub(_row(T, a), cT)))
        q[body[a], 0], q[body[a], 1], q[body[a], 2] = f


# --------------------------------------------------------------------------------------------
# One frame

@_compiled(inline="always")
def _torso_points(p, t, params, state, variant, q):
    """The points the torso frames are built from, into ``q (25, 3)``: the segmented torso's
    fitted torso points where the template runs, the measured points elsewhere. Returns
    ``q`` or ``p`` (no template). Only the torso's points (:data:`WHOLE_BODY`) of ``q`` are
    written: the frames and the limb fit's roots read nothing else."""
    if params[P_TEMPLATE] == 0.0 or variant != SEGMENTED:
        return p
    for j in WHOLE_BODY:
        q[j, 0], q[j, 1], q[j, 2] = p[j, 0], p[j, 1], p[j, 2]
    tau, outlier = params[P_TAU], params[P_OUTLIER]
    su, sl, sw = state[S_UPPER:S_LOWER], state[S_LOWER:S_WHOLE], state[S_WHOLE:S_BEND]
    ku, kl, kw = len(UPPER_BODY), len(LOWER_BODY), len(WHOLE_BODY)
    Tu, Tl = as_rows(su[12:12 + 3 * ku], ku, 3), as_rows(sl[12:12 + 3 * kl], kl, 3)
    Tw = as_rows(sw[12:12 + 3 * kw], kw, 3)
    ok_u, use_u, cPu, cTu, ss_u = _template_fit(p, UPPER_BODY, outlier, su)
    ok_l, use_l, cPl, cTl, ss_l = _template_fit(p, LOWER_BODY, outlier, sl)
    Ru = (su[3], su[4], su[5], su[6], su[7], su[8], su[9], su[10], su[11])
    Rl = (sl[3], sl[4], sl[5], sl[6], sl[7], sl[8], sl[9], sl[10], sl[11])
    if params[P_SHRINK] != 0.0 and ok_u and ok_l:
        ok_w, use_w, cPw, cTw, ss_w = _template_fit(p, WHOLE_BODY, outlier, sw)
        bend = state[S_BEND:STATE_SIZE]
        if ok_w:
            # The points' variance from the two bodies' residuals (12 parameters fitted).
            n_u, n_l = 0, 0
            for a in range(ku):
                n_u += (use_u >> a) & 1
            for a in range(kl):
                n_l += (use_l >> a) & 1
            dof = 3 * (n_u + n_l) - 12
            dt = max(t - bend[1], 0.0)
            bend[0] += 1.0
            bend[1] = t
            alpha = max(dt / (tau + dt), 1.0 / bend[0])
            if dof > 0:
                bend[2] += alpha * ((ss_u + ss_l) / dof - bend[2])
            sigma2 = bend[2]
            if sigma2 > SHRINK_MIN_VARIANCE_M2:
                iJw = _inverse_sym(_inertia(Tw, kw, use_w, cTw))
                Rw = (sw[3], sw[4], sw[5], sw[6], sw[7], sw[8], sw[9], sw[10], sw[11])
                axes = _body_axes(Tw)
                noise_u = _bend_noise(Tu, ku, use_u, cTu, Tw, use_w, cTw, UPPER_IN_WHOLE,
                                      _inverse_sym(_inertia(Tu, ku, use_u, cTu)), iJw, axes)
                noise_l = _bend_noise(Tl, kl, use_l, cTl, Tw, use_w, cTw, LOWER_IN_WHOLE,
                                      _inverse_sym(_inertia(Tl, kl, use_l, cTl)), iJw, axes)
                Ru = _shrunk_rotation(Rw, Ru, noise_u, bend[3:9], alpha, sigma2, axes)
                Rl = _shrunk_rotation(Rw, Rl, noise_l, bend[9:15], alpha, sigma2, axes)
        _template_update(p, WHOLE_BODY, t, tau, sw, ok_w, use_w, cPw)
    elif params[P_SHRINK] != 0.0:     # the whole torso's shape keeps up all the same
        ok_w, use_w, cPw, cTw, ss_w = _template_fit(p, WHOLE_BODY, outlier, sw)
        _template_update(p, WHOLE_BODY, t, tau, sw, ok_w, use_w, cPw)
    # SpineMid belongs to both bodies: the mean of the two fits (or of a fit and the
    # measured point where only one body is fitted).
    u = _add(cPu, _rotate(Ru, _sub(_row(Tu, 0), cTu))) if ok_u else _v(p, SPINE_MID)
    w = _add(cPl, _rotate(Rl, _sub(_row(Tl, 1), cTl))) if ok_l else _v(p, SPINE_MID)
    if ok_u:
        _put_fitted(q, UPPER_BODY, Tu, cPu, cTu, Ru)
    if ok_l:
        _put_fitted(q, LOWER_BODY, Tl, cPl, cTl, Rl)
    for i in range(3):
        q[SPINE_MID, i] = 0.5 * (u[i] + w[i]) if math.isfinite(u[i]) and math.isfinite(w[i]) \
            else (u[i] if math.isfinite(u[i]) else w[i])
    _template_update(p, UPPER_BODY, t, tau, su, ok_u, use_u, cPu)
    _template_update(p, LOWER_BODY, t, tau, sl, ok_l, use_l, cPl)
    return q


#: The limb chains of the limb fit: root (a torso point), middle, end (Kinect joints).
LIMB_CHAINS = np.array([[SHOULDER[0], ELBOW[0], WRIST[0]], [SHOULDER[1], ELBOW[1], WRIST[1]],
                        [HIP[0], KNEE[0], ANKLE[0]], [HIP[1], KNEE[1], ANKLE[1]]])
#: Newton steps of the limb fit: quadratic from the start (the measured middle point on its
#: sphere), the fixed point is reached to rounding in three or four.
LIMB_FIT_STEPS = 4
#: A Newton step shorter than this (m^2, squared: 10 nm) ends the fit; with quadratic
#: convergence the next one would be below 1e-14 m.
LIMB_FIT_STEP_M2 = 1e-16
#: Bone lengths not confirmed by a plausible frame for this long (s) are measured anew: a leap
#: lasts a frame or two, a length that stays off is the demonstrator's.
LIMB_RESTART_S = 0.5


@_compiled(inline="always")
def _on_sphere(centre, point, radius):
    """The point at ``radius`` from ``centre`` nearest ``point`` (``point`` itself when it is
    the centre)."""
    d = _sub(point, centre)
    length = _norm(d)
    if not length > 0.0:
        return point
    return _add(centre, _mul(d, radius / length))


@_compiled(inline="always")
def _chain_step(m, chain):
    """One step of the limb fit (:func:`_chain_fits`) of ``chain`` from its middle point ``m``:
    ``(the next m, whether the fit ends)``."""
    _, root, mid, end, a, b = chain
    inv_a = 1.0 / a
    n = _mul(_sub(m, root), inv_a)
    dv = _sub(end, m)
    r = _norm(dv)
    if not r > 0.0:
        return m, True
    inv_r = 1.0 / r
    u = _mul(dv, inv_r)
    g = _sub(_mul(_sub(m, mid), 2.0), _mul(u, 2.0 * (r - b)))
    k = (r - b) * inv_r
    # Euclidean Hessian 2 I + 2 u u^T + 2 k (I - u u^T), less the sphere's curvature term, on
    # the tangent plane: alpha I + beta w w^T with w = u's tangent part. Its inverse is
    # Sherman-Morrison's (no tangent basis: no square root).
    g_n = _dot(g, n)
    alpha = 2.0 + 2.0 * k - g_n * inv_a
    beta = 2.0 * (1.0 - k)
    w = _sub(u, _mul(n, _dot(u, n)))
    g_t = _sub(g, _mul(n, g_n))
    along = alpha + beta * _dot(w, w)       # the eigenvalue along w; alpha across it
    if alpha > 0.0 and along > 0.0:
        x = _mul(_sub(_mul(g_t, along), _mul(w, beta * _dot(w, g_t))), -1.0 / (alpha * along))
        # Converged where the step is this short: the next one would be rounding.
        return _on_sphere(root, _add(m, x), a), _dot(x, x) < LIMB_FIT_STEP_M2
    return _on_sphere(root, _mul(_add(mid, _sub(end, _mul(u, b))), 0.5), a), False


@_compiled(inline="always")
def _chain_start(chain):
    fit, root, mid, _, a, _ = chain
    return (_on_sphere(root, mid, a), False) if fit else (mid, True)


@_compiled()
def _chain_fits(c0, c1, c2, c3):
    """The limb fit of the four chains ``c = (fit, root, mid, end, a, b)``: for each to fit,
    the middle point ``m`` at ``a`` from ``root`` minimising ``|m - mid|^2 + (|end - m| -
    b)^2`` (the end point then at ``b`` from ``m``, nearest ``end``), by Newton's method on the
    sphere from the measured middle point on the sphere (a fixed-point step where the Hessian is
    not positive definite); the others keep ``mid``. The chains take their steps in turn: they
    are independent, so the processor overlaps one chain's square roots and divisions with the
    others' (each chain's arithmetic is its own, whatever the others do)."""
    m0, d0 = _chain_start(c0)
    m1, d1 = _chain_start(c1)
    m2, d2 = _chain_start(c2)
    m3, d3 = _chain_start(c3)
    for _ in range(LIMB_FIT_STEPS):
        if d0 and d1 and d2 and d3:
            break
        if not d0:
            m0, d0 = _chain_step(m0, c0)
        if not d1:
            m1, d1 = _chain_step(m1, c1)
        if not d2:
            m2, d2 = _chain_step(m2, c2)
        if not d3:
            m3, d3 = _chain_step(m3, c3)
    return m0, m1, m2, m3


@_compiled()
def _leg_plane(hip, knee, ankle, x):
    """Knee and ankle projected onto the least-squares plane through the hip that contains the
    lower torso's forward axis ``x``: with HipYawPitch held (GA-LVVJ's legs) thigh and tibia
    are ``R_x(HipRoll)`` of vectors in the torso's x-z plane, so that plane holds both, and its
    roll is decided by the ankle's long lever as well as the knee's. Unchanged where ``x`` is
    undefined or the leg lies along it."""
    if not _finite3(x):
        return knee, ankle
    rk, ra = _sub(knee, hip), _sub(ankle, hip)
    kp = _sub(rk, _mul(x, _dot(x, rk)))
    ap = _sub(ra, _mul(x, _dot(x, ra)))
    # The plane's normal n (perpendicular to x) minimises (n . kp)^2 + (n . ap)^2: the
    # eigenvector of the smaller eigenvalue of kp kp^T + ap ap^T in the plane normal to x.
    ap2, kp2 = _dot(ap, ap), _dot(kp, kp)
    e1, length = (ap, math.sqrt(ap2)) if ap2 > kp2 else (kp, math.sqrt(kp2))
    if not length > 1e-9:
        return knee, ankle
    e1 = _mul(e1, 1.0 / length)
    e2 = _cross(x, e1)
    k1, k2, a1, a2 = _dot(kp, e1), _dot(kp, e2), _dot(ap, e1), _dot(ap, e2)
    sxx, syy, sxy = k1 * k1 + a1 * a1, k2 * k2 + a2 * a2, k1 * k2 + a1 * a2
    # The in-plane direction (of the larger eigenvalue) at angle phi from e1, phi half of
    # atan2(y, x): its cosine and sine by the half-angle formulas (tan phi = y / (r + x)
    # = (r - x) / y), with atan2's answers for signed zeros.
    x, y = sxx - syy, 2.0 * sxy
    r = math.sqrt(x * x + y * y)
    if 0.0 < r < math.inf:
        c, s = (r + x, y) if x >= 0.0 else (abs(y), math.copysign(r - x, y))
        length = math.sqrt(c * c + s * s)
        c, s = c / length, s / length
    else:
        phi = 0.5 * math.atan2(y, x)
        c, s = math.cos(phi), math.sin(phi)
    n = _add(_mul(e1, -s), _mul(e2, c))
    return _sub(knee, _mul(n, _dot(n, rk))), _sub(ankle, _mul(n, _dot(n, ra)))


@_compiled(inline="always")
def _limb_points(p, q, t, variant, params, state, out, x_left, x_right):
    """The points the limb vectors are read from, into ``out (25, 3)``: the measured ones, with
    each limb chain (shoulder, elbow, wrist; hip, knee, ankle) fitted to its two bone lengths
    where the limb fit runs (``P_LIMB``, segmented torso).

    A bone is rigid, so a measured bone length that differs from its running mean is error:
    the middle and end points are moved to the nearest points (least squares over both) at
    which the bones have their running lengths, the root fixed (the torso template's point with
    ``P_LIMB_ANCHOR``; :func:`_chain_fits`). A middle or end point whose bone changed by more
    than ``P_LIMB_OUTLIER`` since the last plausible frame is a leaping error (a bone keeps its
    length, and Kinect's slow, pose-dependent errors change it gradually): it is left out (NaN,
    the angles it decides keep their values) and its bone's mean is not updated; lengths
    unconfirmed for :data:`LIMB_RESTART_S` start again from the frame. The running lengths
    average over ``P_LIMB_TAU`` (an arithmetic mean at first), so an ideal skeleton, whose
    bones never change, is left exactly where it is. Returns ``out``
    or ``p`` (no limb fit).
    """
    if params[P_LIMB] == 0.0 or variant != SEGMENTED:
        return p
    for j in range(p.shape[0]):
        out[j, 0], out[j, 1], out[j, 2] = p[j, 0], p[j, 1], p[j, 2]
    # The chains are independent (their own points and state): each is prepared, then the four
    # are fitted together.
    c0 = _chain_input(0, p, q, t, params, state, out, x_left)
    c1 = _chain_input(1, p, q, t, params, state, out, x_right)
    c2 = _chain_input(2, p, q, t, params, state, out, x_left)
    c3 = _chain_input(3, p, q, t, params, state, out, x_right)
    m0, m1, m2, m3 = _chain_fits(c0, c1, c2, c3)
    _put_chain(out, 0, c0, m0)
    _put_chain(out, 1, c1, m1)
    _put_chain(out, 2, c2, m2)
    _put_chain(out, 3, c3, m3)
    return out


@_compiled(inline="always")
def _chain_input(c, p, q, t, params, state, out, x):
    """Chain ``c`` of :func:`_limb_points` up to its fit (the root, a leaping point left out,
    the running lengths, the leg plane with the lower torso's forward axis ``x``): ``(fit,
    root, mid, end, a, b)`` for :func:`_chain_fits`."""
    tau, outlier = params[P_LIMB_TAU], params[P_LIMB_OUTLIER]
    anchored = params[P_LIMB_ANCHOR] != 0.0
    root_j, mid_j, end_j = LIMB_CHAINS[c, 0], LIMB_CHAINS[c, 1], LIMB_CHAINS[c, 2]
    st = state[S_LIMB + LIMB_STATE * c:S_LIMB + LIMB_STATE * (c + 1)]
    root = _v(q, root_j) if anchored and _finite3(_v(q, root_j)) else _v(p, root_j)
    mid, end = _v(p, mid_j), _v(p, end_j)
    if anchored:
        out[root_j, 0], out[root_j, 1], out[root_j, 2] = root
    have_mid = _finite3(root) and _finite3(mid)
    have_end = _finite3(end) and _finite3(mid)
    len1 = _norm(_sub(mid, root)) if have_mid else NAN
    len2 = _norm(_sub(end, mid)) if have_end else NAN
    # Lengths not confirmed for a while (a new demonstrator, a long gap) are measured anew.
    seen = st[0] > 0.0 and t - st[1] <= LIMB_RESTART_S
    # A leap: the bone's length off both its running mean and its last plausible value
    # (a length that drifts away stays near its last value and is the demonstrator's).
    mid_ok = have_mid and (not seen or abs(len1 - st[4]) <= outlier
                           or abs(len1 - st[2]) <= outlier)
    # A leaping middle point also stretches the second bone: judge the end only with it.
    end_ok = have_end and mid_ok and (not seen or abs(len2 - st[5]) <= outlier
                                      or abs(len2 - st[3]) <= outlier)
    if have_mid and not mid_ok:
        out[mid_j, 0] = out[mid_j, 1] = out[mid_j, 2] = NAN
    if have_end and not end_ok and mid_ok:
        out[end_j, 0] = out[end_j, 1] = out[end_j, 2] = NAN
    if not (mid_ok and end_ok):
        return False, root, mid, end, 0.0, 0.0
    # Both bones measured and plausible: the running lengths, then the fit.
    st[4], st[5] = len1, len2
    if not seen:
        st[0], st[1], st[2], st[3] = 1.0, t, len1, len2
    else:
        dt = max(t - st[1], 0.0)
        st[0] += 1.0
        st[1] = t
        beta = max(dt / (tau + dt), 1.0 / st[0])
        st[2] += beta * (len1 - st[2])
        st[3] += beta * (len2 - st[3])
    if c >= 2 and params[P_LEG_PLANE] != 0.0:
        mid, end = _leg_plane(root, mid, end, x)
    return True, root, mid, end, st[2], st[3]


@_compiled(inline="always")
def _put_chain(out, c, chain, m):
    """A fitted chain's middle point ``m`` and its end point (at ``b`` from ``m``, nearest the
    measured end) into ``out``."""
    fit, _, _, end, _, b = chain
    if fit:
        mid_j, end_j = LIMB_CHAINS[c, 1], LIMB_CHAINS[c, 2]
        out[mid_j, 0], out[mid_j, 1], out[mid_j, 2] = m
        out[end_j, 0], out[end_j, 1], out[end_j, 2] = _on_sphere(m, end, b)


#: A bone-length residual beyond this many running standard deviations counts at this many in
#: the arm shrinkage's noise estimate (Kinect's leaps below ``limb_outlier_m`` would otherwise
#: inflate it), once the chain has been fitted in more than :data:`WINSOR_AFTER_FRAMES` frames.
WINSOR_SD = 3.0
WINSOR_AFTER_FRAMES = 5


@_compiled(inline="always")
def _winsorised(r, var, frames):
    limit = WINSOR_SD * math.sqrt(var)
    if frames > WINSOR_AFTER_FRAMES and abs(r) > limit:
        return math.copysign(limit, r)
    return r


@_compiled(inline="always")
def _shrunk_component(d, st, i, alpha, c, max_sd):
    """Component ``i`` of a direction shrunk towards its running mean (``st[i]``, variance
    ``st[3 + i]``, updated here with weight ``alpha``) by ``S / (S + c)``, ``S`` the running
    variance less the noise's running mean ``st[6]``, by at most ``max_sd`` noise deviations
    ``sqrt(c)``: ``(value, weight)``."""
    _update_running_stats(st, i, d[i], alpha)
    if not c > 0.0:
        return d[i], 1.0
    s = max(st[3 + i] - st[6], 0.0)
    w = s / (s + c)
    # The pull towards the mean is at most max_sd noise deviations: a change far beyond noise
    # (a motion starting) is not held back by a variance still catching up.
    limit = max_sd * math.sqrt(c)
    pull = min(max((1.0 - w) * (d[i] - st[i]), -limit), limit)
    return d[i] - pull, w


@_compiled()
def _shrunk_direction(d, st, alpha, c, max_sd):
    """The unit direction ``d`` (3 components in a torso frame) shrunk per component towards
    its running mean as far as the noise variance ``c`` (per component) explains its running
    variance (the empirical-Bayes rule of :func:`_shrunk_rotation`), and whether it moved."""
    st[6] += alpha * (c - st[6])
    x, wx = _shrunk_component(d, st, 0, alpha, c, max_sd)
    y, wy = _shrunk_component(d, st, 1, alpha, c, max_sd)
    z, wz = _shrunk_component(d, st, 2, alpha, c, max_sd)
    if not (wx < 1.0 or wy < 1.0 or wz < 1.0):
        return d, False
    v = (x, y, z)
    return _mul(v, 1.0 / _norm(v)), True


@_compiled()
def _arm_shrinkage(pl, t, params, state, lu, ru):
    """The arm shrinkage (``P_ARM_SHRINK``, after the limb fit), in place on the limb points
    ``pl``: in each frame in which an arm's chain was fitted, the direction of its upper arm
    and of its forearm, each in the arm's upper-torso frame, is shrunk per component towards
    its running mean (over ``P_ARM_SHRINK_TAU``) by ``S / (S + C)``: ``C`` the direction's
    noise variance, the point noise that the bone's length residuals measure (a rigid bone's
    length changes only by error; a robust running variance over ``P_LIMB_TAU``) over the
    squared bone length, ``S`` the running variance less ``C``'s running mean. Where the
    direction varies far more than noise does (the arm moving) it is left as measured; where
    no more (the arm held), the running mean decides. The bones keep their fitted lengths. A
    noise-free skeleton (length variance under ``SHRINK_MIN_VARIANCE_M2``) is left exactly as
    it is."""
    tau_d, tau_l = params[P_ARM_SHRINK_TAU], params[P_LIMB_TAU]
    max_sd = params[P_ARM_SHRINK_MAX_SD]
    for c in range(2):
        st = state[S_LIMB + LIMB_STATE * c:S_LIMB + LIMB_STATE * (c + 1)]
        if not (st[0] > 0.0 and st[1] == t):       # the chain was not fitted in this frame
            continue
        sh = state[S_ARM_SHRINK + ARM_SHRINK_STATE * c:S_ARM_SHRINK + ARM_SHRINK_STATE * (c + 1)]
        root_j, mid_j, end_j = LIMB_CHAINS[c, 0], LIMB_CHAINS[c, 1], LIMB_CHAINS[c, 2]
        a, b = st[2], st[3]
        if st[0] == 1.0:                             # the chain (re)started: so do its stats
            for i in range(ARM_SHRINK_STATE):
                sh[i] = 0.0
            sh[1], sh[2] = a, b
            alpha = beta = 1.0
        else:
            dt = max(t - sh[0], 0.0)
            beta = max(dt / (tau_l + dt), 1.0 / st[0])
            alpha = max(dt / (tau_d + dt), 1.0 / st[0])
        sh[0] = t
        # The measured lengths' residuals from the running lengths before this frame's update.
        r1 = _winsorised(st[4] - sh[1], sh[3], st[0])
        r2 = _winsorised(st[5] - sh[2], sh[4], st[0])
        sh[3] = (1.0 - beta) * (sh[3] + beta * r1 * r1)
        sh[4] = (1.0 - beta) * (sh[4] + beta * r2 * r2)
        sh[1], sh[2] = a, b
        frame = lu if c == 0 else ru
        if not (_finite3(frame[0]) and _finite3(frame[1]) and _finite3(frame[2])):
            continue
        root, mid, end = _v(pl, root_j), _v(pl, mid_j), _v(pl, end_j)
        c1 = sh[3] / (a * a) if sh[3] > SHRINK_MIN_VARIANCE_M2 else 0.0
        c2 = sh[4] / (b * b) if sh[4] > SHRINK_MIN_VARIANCE_M2 else 0.0
        u = _mul(_sub(mid, root), 1.0 / a)
        f = _mul(_sub(end, mid), 1.0 / b)
        du, moved_u = _shrunk_direction((_dot(frame[0], u), _dot(frame[1], u),
                                         _dot(frame[2], u)), sh[5:12], alpha, c1, max_sd)
        df, moved_f = _shrunk_direction((_dot(frame[0], f), _dot(frame[1], f),
                                         _dot(frame[2], f)), sh[12:19], alpha, c2, max_sd)
        if moved_u:
            mid = _add(root, _mul(_combo(frame, du), a))
            pl[mid_j, 0], pl[mid_j, 1], pl[mid_j, 2] = mid
        if moved_u or moved_f:
            pl[end_j, 0], pl[end_j, 1], pl[end_j, 2] = _add(mid, _mul(
                _combo(frame, df) if moved_f else f, b))


@_compiled()
def step_points(p, t, variant, params, state, scratch):
    """The points and torso frames of one frame's step: ``(pl, lu, ru, ll, rl, head)``, the
    points the limb vectors are read from (:func:`_limb_points`, then :func:`_arm_shrinkage`)
    and the five torso frames
    (:func:`_segment_frames`) built from the torso template's points (:func:`_torso_points`);
    ``scratch (50, 3)`` holds the points where they are not ``p`` itself."""
    q = _torso_points(p, t, params, state, variant, scratch[:N_POINTS])
    lu, ru, ll, rl, head = _segment_frames(q, variant, params[P_DEGENERATE], state)
    pl = _limb_points(p, q, t, variant, params, state, scratch[N_POINTS:], ll[0], rl[0])
    if params[P_ARM_SHRINK] != 0.0 and pl is not p:
        _arm_shrinkage(pl, t, params, state, lu, ru)
    return pl, lu, ru, ll, rl, head


@_compiled()
def usable_points(points, joint_state, hold_inferred, out):
    """``points`` with the points the Kinect did not track (and, with ``hold_inferred``, those
    it only inferred) set to NaN, into ``out``; ``points`` itself without ``joint_state``."""
    if joint_state is None:
        return points
    lowest = 2 if hold_inferred else 1
    for j in range(points.shape[0]):
        usable = joint_state[j] >= lowest
        for i in range(3):
            out[j, i] = points[j, i] if usable else NAN
    return out


@_compiled()
def _single_frame(q, ds):
    return _torso_frame(_sub(_v(q, SPINE_SHOULDER), _v(q, SPINE_BASE)),
                        _sub(_v(q, SHOULDER[0]), _v(q, SHOULDER[1])), 1.0, ds)


@_compiled(inline="always")
def _segment_frames(q, variant, ds, state):
    """The five torso frames (left/right upper, left/right lower, head) of a variant."""
    if variant == SEGMENTED:
        up = _sub(_v(q, SPINE_SHOULDER), _v(q, SPINE_MID))
        down = _sub(_v(q, SPINE_MID), _v(q, SPINE_BASE))
        lu = _torso_frame(up, _sub(_v(q, SHOULDER[0]), _v(q, SPINE_SHOULDER)), 1.0, ds)
        ru = _torso_frame(up, _sub(_v(q, SHOULDER[1]), _v(q, SPINE_SHOULDER)), -1.0, ds)
        ll = _torso_frame(down, _sub(_v(q, HIP[0]), _v(q, SPINE_BASE)), 1.0, ds)
        rl = _torso_frame(down, _sub(_v(q, HIP[1]), _v(q, SPINE_BASE)), -1.0, ds)
        # Head: both upper frames share z, so their mean x bisects the two shoulder normals.
        x_sum = _add(lu[0], ru[0])
        x = _mul(x_sum, 1.0 / _norm(x_sum))
        z = lu[2]
        head = (x, _cross(z, x), z)
        return lu, ru, ll, rl, head
    if variant == SINGLE:
        f = _single_frame(q, ds)
        return f, f, f, f, f
    # WORLD: fixed at the first frame where the single frame is defined: camera +y up (the
    # levelled vertical), x the demonstrator's forward then, made horizontal.
    if state[S_WORLD] == 0.0:
        x = _single_frame(q, ds)[0]
        if _finite3(x):
            flat = (x[0], 0.0, x[2])
            length = _norm(flat)
            if length > 1e-9:
                forward = _mul(flat, 1.0 / length)
                up = (0.0, 1.0, 0.0)
                left = _cross(up, forward)
                state[S_WORLD] = 1.0
                for i in range(3):
                    state[S_WORLD + 1 + i] = forward[i]
                    state[S_WORLD + 4 + i] = left[i]
                    state[S_WORLD + 7 + i] = up[i]
    if state[S_WORLD] == 0.0:
        return _NAN_FRAME, _NAN_FRAME, _NAN_FRAME, _NAN_FRAME, _NAN_FRAME
    w = state[S_WORLD + 1:S_WORLD + 10]
    f = ((w[0], w[1], w[2]), (w[3], w[4], w[5]), (w[6], w[7], w[8]))
    return f, f, f, f, f


@_compiled(inline="always")
def _write_frame(frames_out, slot, frame):
    for j in range(3):
        for i in range(3):
            frames_out[slot, i, j] = frame[j][i]


@_compiled()
def _side(p, side, upper, lower, params, state, angles, weights, frames_out):
    """Arm and leg angles of one side (0 left, 1 right) into ``angles``/``weights``."""
    s = 1.0 if side == 0 else -1.0
    base = _SIDE_BASE[side]
    ds, ill, well = params[P_DEGENERATE], params[P_ILL], params[P_WELL]
    last = state[S_LAST:S_LAST + N_CANONICAL]

    # Shoulder: upper arm u = R_y(p) R_z(r) e_x in the upper-torso frame.
    arm = _sub(_v(p, ELBOW[side]), _v(p, SHOULDER[side]))
    ux, uy, uz = _dot(upper[0], arm), _dot(upper[1], arm), _dot(upper[2], arm)
    u_norm = _norm(arm)
    u_xz = math.sqrt(ux * ux + uz * uz)
    present = (math.isfinite(ux) and math.isfinite(uy) and math.isfinite(uz)
               and u_norm > TRIVIAL_M)
    pitch_w = conditioning_weight(u_xz / u_norm, ill, well, ds) if present else 0.0
    roll_w = 1.0 if present else 0.0
    i_pitch, i_roll = base + _SHOULDER_PITCH, base + _SHOULDER_ROLL
    pitch = blend(last[i_pitch], math.atan2(-uz, ux), pitch_w)
    roll = blend(last[i_roll], math.atan2(uy, u_xz), roll_w)
    angles[i_pitch], weights[i_pitch] = pitch, pitch_w
    angles[i_roll], weights[i_roll] = roll, roll_w
    if pitch_w >= 1.0 and present:
        # Read from the vector itself: exact, no trigonometry.
        x_ua = _mul(arm, 1.0 / u_norm)
        z_ua = _mul(_sub(_mul(upper[2], ux), _mul(upper[0], uz)), 1.0 / u_xz)
        upper_arm = (x_ua, _cross(z_ua, x_ua), z_ua)
    else:
        cp, sp, cr, sr = math.cos(pitch), math.sin(pitch), math.cos(roll), math.sin(roll)
        upper_arm = (_combo(upper, (cp * cr, sr, -sp * cr)),
                     _combo(upper, (-cp * sr, cr, sp * sr)), _combo(upper, (sp, 0.0, cp)))

    # Elbow: forearm f = R_x(ey) R_z(er) e_x in the upper-arm frame.
    fore = _sub(_v(p, WRIST[side]), _v(p, ELBOW[side]))
    fx, fy, fz = _dot(upper_arm[0], fore), _dot(upper_arm[1], fore), _dot(upper_arm[2], fore)
    f_norm = _norm(fore)
    f_yz = math.sqrt(fy * fy + fz * fz)
    present = (math.isfinite(fx) and math.isfinite(fy) and math.isfinite(fz)
               and f_norm > TRIVIAL_M)
    yaw_w = conditioning_weight(f_yz / f_norm, ill, well, ds) if present else 0.0
    i_yaw, i_eroll = base + _ELBOW_YAW, base + _ELBOW_ROLL
    # sin(ElbowRoll) has the sign -s: dividing (f_y, f_z) by it is multiplying them by -s.
    angles[i_yaw] = blend(last[i_yaw], math.atan2(-s * fz, -s * fy), yaw_w)
    weights[i_yaw] = yaw_w
    eroll_w = 1.0 if present else 0.0
    angles[i_eroll] = blend(last[i_eroll], -s * math.atan2(f_yz, fx), eroll_w)
    weights[i_eroll] = eroll_w

    # Hip, HipYawPitch = 0: thigh d = R_x(hr) R_y(hp) (-e_z) in the lower-torso frame.
    thigh = _sub(_v(p, KNEE[side]), _v(p, HIP[side]))
    dx, dy, dz = _dot(lower[0], thigh), _dot(lower[1], thigh), _dot(lower[2], thigh)
    d_norm = _norm(thigh)
    d_yz = math.sqrt(dy * dy + dz * dz)
    present = (math.isfinite(dx) and math.isfinite(dy) and math.isfinite(dz)
               and d_norm > TRIVIAL_M)
    hroll_w = conditioning_weight(d_yz / d_norm, ill, well, ds) if present else 0.0
    hpitch_w = 1.0 if present else 0.0
    i_hroll = base + _HIP_ROLL[side]
    i_hpitch, i_knee = i_hroll + 1, i_hroll + 2
    hip_roll = blend(last[i_hroll], math.atan2(dy, -dz), hroll_w)
    hip_pitch = blend(last[i_hpitch], -math.atan2(dx, d_yz), hpitch_w)
    angles[i_hroll], weights[i_hroll] = hip_roll, hroll_w
    angles[i_hpitch], weights[i_hpitch] = hip_pitch, hpitch_w
    if hroll_w >= 1.0 and present:
        z_th = _mul(thigh, -1.0 / d_norm)
        y_th = _mul(_sub(_mul(lower[2], dy), _mul(lower[1], dz)), 1.0 / d_yz)
        thigh_frame = (_cross(y_th, z_th), y_th, z_th)
    else:
        cr, sr, cp, sp = (math.cos(hip_roll), math.sin(hip_roll), math.cos(hip_pitch),
                          math.sin(hip_pitch))
        thigh_frame = (_combo(lower, (cp, sr * sp, -cr * sp)), _combo(lower, (0.0, cr, sr)),
                       _combo(lower, (sp, -sr * cp, cr * cp)))

    # Knee: the 3-D bend between thigh and tibia, a flexion; a small bend takes its sign from
    # the tibia's side in the thigh frame (a hyperextension).
    tibia = _sub(_v(p, ANKLE[side]), _v(p, KNEE[side]))
    tx, tz = _dot(thigh_frame[0], tibia), _dot(thigh_frame[2], tibia)
    bend = math.atan2(_norm(_cross(thigh, tibia)), _dot(thigh, tibia))
    present = (math.isfinite(bend) and math.isfinite(tx) and math.isfinite(tz)
               and _norm(tibia) > TRIVIAL_M and d_norm > TRIVIAL_M)
    backwards = math.atan2(-tx, -tz) < 0.0 and bend <= params[P_HYPEREXTENSION]
    knee_w = 1.0 if present else 0.0
    knee = blend(last[i_knee], -bend if backwards else bend, knee_w)
    angles[i_knee], weights[i_knee] = knee, knee_w
    # The feet stay parallel to their lower-torso frame.
    angles[i_knee + 1], weights[i_knee + 1] = -(hip_pitch + knee), min(hpitch_w, knee_w)
    angles[i_knee + 2], weights[i_knee + 2] = -hip_roll, hroll_w
    _write_frame(frames_out, _UPPER_ARM[side], upper_arm)
    _write_frame(frames_out, _THIGH[side], thigh_frame)


@_compiled()
def galvvj_step(p, t, variant, params, state, angles, weights, frames_out, scratch):
    """GA-LVVJ of one frame.

    Args:
        p: ``(25, 3)`` the frame's points (camera metres, NaN where not to be used).
        t: its time (s).
        variant: :data:`SEGMENTED`, :data:`SINGLE` or :data:`WORLD`.
        params: :data:`N_PARAMS` floats (the ``P_*`` positions).
        state: :data:`STATE_SIZE` floats carried from frame to frame (:func:`initial_state`).
        angles, weights: ``(25,)`` out, canonical order (constant joints 0 with weight 1).
        frames_out: ``(9, 3, 3)`` out, the frames of ``mapping._FRAME_KEYS`` (columns = axes).
        scratch: ``(50, 3)`` floats the step may overwrite (the torso template's points, then
            the limb fit's).
    """
    for i in range(N_CANONICAL):
        angles[i] = 0.0
        weights[i] = 1.0
    p, lu, ru, ll, rl, head = step_points(p, t, variant, params, state, scratch)
    ds = params[P_DEGENERATE]
    _write_frame(frames_out, _LEFT_UPPER, lu)
    _write_frame(frames_out, _RIGHT_UPPER, ru)
    _write_frame(frames_out, _LEFT_LOWER, ll)
    _write_frame(frames_out, _RIGHT_LOWER, rl)
    _write_frame(frames_out, _HEAD_FRAME, head)
    _side(p, 0, lu, ll, params, state, angles, weights, frames_out)
    _side(p, 1, ru, rl, params, state, angles, weights, frames_out)
    # Head pitch from the Neck->Head vector: forward tilt = looking down = positive HeadPitch.
    vec = _sub(_v(p, HEAD), _v(p, NECK))
    hx, hz = _dot(head[0], vec), _dot(head[2], vec)
    h_norm = _norm(vec)
    present = math.isfinite(hx) and math.isfinite(hz) and h_norm > TRIVIAL_M
    w = (conditioning_weight(math.sqrt(hx * hx + hz * hz) / h_norm, params[P_ILL],
                             params[P_WELL], ds) if present else 0.0)
    angles[HEAD_PITCH] = blend(state[S_LAST + HEAD_PITCH], math.atan2(hx, hz), w)
    weights[HEAD_PITCH] = w
    for i in range(N_CANONICAL):
        state[S_LAST + i] = angles[i]


@_compiled()
def galvvj_batch(points, times, variant, params, state, angles, weights, frames_out):
    """:func:`galvvj_step` over ``points (n, 25, 3)``, into ``(n, 25)``, ``(n, 25)``,
    ``(n, 9, 3, 3)``; ``state`` is carried in and left at the last frame."""
    scratch = np.empty((2 * points.shape[1], 3))
    for k in range(points.shape[0]):
        galvvj_step(points[k], times[k], variant, params, state, angles[k], weights[k],
                    frames_out[k], scratch)


def warm_up() -> None:
    """Compile (or load from numba's cache) the step, outside any timed region."""
    params = np.array([1e-3, 0.05, 0.2, 0.2, 1.0, 3.0, 0.06, 1.0, 1.0, 10.0, 0.1, 1.0, 1.0])
    points = np.zeros((2, 25, 3))
    points[:, :, 1] = np.arange(25)[None] * 0.01
    for variant in (SEGMENTED, SINGLE, WORLD):
        galvvj_batch(points, np.array([0.0, 1.0 / 30]), variant, params,
                     initial_state(np.zeros(N_CANONICAL)), np.zeros((2, 25)), np.zeros((2, 25)),
                     np.zeros((2, N_FRAMES, 3, 3)))


# --------------------------------------------------------------------------------------------
# The robot side of one frame: head and hands, the robot's joint space, continuous targets

#: Robot column kinds (``kind`` array of :func:`targets_step`).
KIND_ANGLE, KIND_HAND, KIND_HEAD = 0, 1, 2
_HANDS = (5, 17)                       # canonical LHand, RHand
_HEAD_YAW = 23
_HAND_OPEN, _HAND_CLOSED = 2, 3        # Kinect HandState

# Target state layout, by offset (the link vectors follow, then the previous targets).
T_FRAMES = 0                           # frames seen
T_FACE = 1                             # the last head yaw and pitch from the face (2)
T_HANDS = 3                            # the last hand openings (2)
T_TURN = 5                             # cos and sin of turn_rad (set at the first frame)
T_LINKS = 7


def target_state_size(n_links: int, n_columns: int) -> int:
    return T_LINKS + 4 * n_links + n_columns


def initial_target_state(n_links: int, initial_targets: np.ndarray) -> np.ndarray:
    state = np.zeros(target_state_size(n_links, len(initial_targets)))
    state[T_LINKS + 4 * n_links:] = initial_targets
    return state


#: Where ``sin(angle - limit)`` is this far from 0 its sign decides ``angle > limit`` (its
#: rounding error is about 1e-16); nearer, atan2 decides.
_TURN_MARGIN = 1e-9


@_compiled(inline="always")
def _turned_more(u, before, limit, cos_limit, sin_limit):
    """``atan2(|u x before|, u . before) > limit`` (unit vectors, ``limit`` in [0, pi]) mostly
    without the arc tangent: beyond :data:`_TURN_MARGIN` of ``cos(limit)`` the cosine alone
    decides (the angle falls on [0, pi], where the cosine decreases); nearer, the sign of
    ``sin(angle - limit)``, which is positive exactly where the angle exceeds the limit; within
    the margin of 0 of that too, the arc tangent itself, so the answer is atan2's."""
    cosine = _dot(u, before)
    if cosine < cos_limit - _TURN_MARGIN:
        return True
    if cosine > cos_limit + _TURN_MARGIN:
        return False
    sine = _norm(_cross(u, before))
    d = sine * cos_limit - cosine * sin_limit
    if d > _TURN_MARGIN:
        return True
    if d < -_TURN_MARGIN:
        return False
    return math.atan2(sine, cosine) > limit


@_compiled(inline="always")
def targets_step(angles, p, face, hands, use_face, canon, sign, offset, lower, upper, kind,
                 periodic, link_a, link_b, joint_links, max_jump, turn_rad, tstate,
                 human_out, target_out, limited_out, held_out):
    """The robot side of one frame, after :func:`galvvj_step`.

    ``angles (25,)`` canonical GA-LVVJ angles (hands and, with ``use_face``, the head taken from
    ``hands (2,)`` Kinect hand states and ``face (3,)`` face angles, each keeping its last value
    where undecided); each robot column c is ``sign[c] * angle[canon[c]] + offset[c]``; then
    scan 2 of :mod:`imitate_eval.continuity` (:func:`~imitate_eval.continuity.next_target`):
    the branch inside [lower, upper] nearest the previous target, clamped, and at most
    ``max_jump`` from it unless a link deciding it (rows of ``joint_links``, indices into the
    links ``link_a -> link_b``) turned by more than ``turn_rad`` since the last frame it was
    seen in. ``held_out (25,)``: hands and head kept
    from an earlier frame.
    """
    first = tstate[T_FRAMES] == 0.0
    tstate[T_FRAMES] += 1.0
    if first:          # the link-turn test's constants, once (turn_rad is fixed)
        tstate[T_TURN], tstate[T_TURN + 1] = math.cos(turn_rad), math.sin(turn_rad)
    for i in range(N_CANONICAL):
        held_out[i] = False
    for side in range(2):
        state = hands[side]
        if state == _HAND_OPEN or state == _HAND_CLOSED:
            tstate[T_HANDS + side] = 1.0 if state == _HAND_OPEN else 0.0
        else:
            held_out[_HANDS[side]] = True
        angles[_HANDS[side]] = tstate[T_HANDS + side]
    if use_face:
        head = (face[1], -face[0])        # yaw to the left, chin up = negative NAO pitch
        for k in range(2):
            if math.isfinite(head[k]):
                tstate[T_FACE + k] = head[k]
            else:
                held_out[_HEAD_YAW + k] = True
            angles[_HEAD_YAW + k] = tstate[T_FACE + k]
    n_links = len(link_a)
    # Which links turned fast, as bits (a frame allocates nothing); more than 64 links: none.
    fast = 0
    cos_turn, sin_turn = tstate[T_TURN], tstate[T_TURN + 1]
    for li in range(n_links):
        v = _sub(_v(p, link_b[li]), _v(p, link_a[li]))
        length = _norm(v)
        if not (math.isfinite(length) and length > TRIVIAL_M):
            continue
        u = _mul(v, 1.0 / length)
        base = T_LINKS + 4 * li
        if tstate[base + 3] != 0.0 and li < 64:
            before = (tstate[base], tstate[base + 1], tstate[base + 2])
            if _turned_more(u, before, turn_rad, cos_turn, sin_turn):
                fast |= 1 << li
        tstate[base], tstate[base + 1], tstate[base + 2], tstate[base + 3] = u[0], u[1], u[2], 1.0
    previous_targets = tstate[T_LINKS + 4 * n_links:]
    for c in range(len(canon)):
        j = canon[c]
        allow = first or kind[c] == KIND_HAND
        if fast != 0 and not allow and not (kind[c] == KIND_HEAD and use_face):
            for m in range(joint_links.shape[1]):     # by index: a row view costs refcounts
                li = joint_links[j, m]
                if li >= 0 and li < 64 and (fast >> li) & 1:
                    allow = True
        h, target, limited = next_target(sign[c] * angles[j] + offset[c], previous_targets[c],
                                         lower[c], upper[c], periodic[c], allow, max_jump)
        human_out[c], target_out[c], limited_out[c] = h, target, limited
        previous_targets[c] = target


@_compiled()
def map_batch(points, times, variant, params, state, face, hands, use_face, canon, sign,
              offset, lower, upper, kind, periodic, link_a, link_b, joint_links, max_jump,
              turn_rad, tstate, angles, weights, frames_out, human, target, limited, held):
    """:func:`galvvj_step` and :func:`targets_step` over every frame (``map_session``)."""
    # The call's own arguments, borrowed for its duration (kernel_views: the row views of
    # every frame then cost no reference counts).
    (points, times, params, state, face, hands, canon, sign, offset, lower, upper, kind,
     periodic, link_a, link_b, joint_links, tstate, angles, weights, frames_out, human, target,
     limited, held) = (
        borrowed(points), borrowed(times), borrowed(params), borrowed(state), borrowed(face),
        borrowed(hands), borrowed(canon), borrowed(sign), borrowed(offset), borrowed(lower),
        borrowed(upper), borrowed(kind), borrowed(periodic), borrowed(link_a),
        borrowed(link_b), borrowed(joint_links), borrowed(tstate), borrowed(angles),
        borrowed(weights), borrowed(frames_out), borrowed(human), borrowed(target),
        borrowed(limited), borrowed(held))
    scratch = np.empty((2 * points.shape[1], 3))
    for k in range(points.shape[0]):
        galvvj_step(points[k], times[k], variant, params, state, angles[k], weights[k],
                    frames_out[k], scratch)
        targets_step(angles[k], points[k], face[k], hands[k], use_face, canon, sign, offset,
                     lower, upper, kind, periodic, link_a, link_b, joint_links, max_jump,
                     turn_rad, tstate, human[k], target[k], limited[k], held[k])


# --------------------------------------------------------------------------------------------
# One frame for a per-frame caller: everything in two flat buffers, so that a call from Python
# checks few arguments (numba's dispatch costs a few hundred nanoseconds per argument, and
# boxing a returned array a microsecond: the targets go into the caller's array instead)

#: ``ints`` header of :func:`pack_frame_context`, by position.
_I_VARIANT, _I_COLUMNS, _I_LINKS, _I_WIDTH, _I_HOLD_INFERRED = range(5)
_I_HEADER = 5


def pack_frame_context(variant, params, state, canon, sign, offset, lower, upper, kind,
                       periodic, link_a, link_b, joint_links, max_jump, turn_rad, tstate,
                       hold_inferred=False):
    """``(floats, ints)``: the arguments of :func:`galvvj_step` and :func:`targets_step` that
    stay from frame to frame, their state and every scratch array of a step, in the layout
    :func:`frame_step` reads. ``hold_inferred``: inferred points are not used (the "hold"
    policy)."""
    columns, n_links, width = len(canon), len(link_a), joint_links.shape[1]
    flags = np.zeros(columns + N_CANONICAL)             # limited, held (as 0/1)
    ints = np.concatenate([[variant, columns, n_links, width, int(hold_inferred)], canon, kind,
                           periodic, link_a, link_b, joint_links.ravel(), flags]).astype(np.int64)
    scratch = np.zeros(2 * N_CANONICAL + 9 * N_FRAMES + columns + 3 * 3 * N_POINTS)
    floats = np.concatenate([params, [max_jump, turn_rad], sign, offset, lower, upper, state,
                             tstate, scratch]).astype(np.float64)
    return floats, ints


@_compiled(inline="always")
def unpack_context(floats, ints, n_slots):
    """Views of the fixed arguments in a per-frame context (:func:`pack_frame_context`, or
    ``limb_kernels.pack_robot_context`` with ``n_slots`` angle slots): the targets' columns,
    links and flags, the parameters and the columns' conversion and limits, and the offset in
    ``floats`` where the caller's own part (state, scratch) begins."""
    columns, n_links, width = ints[_I_COLUMNS], ints[_I_LINKS], ints[_I_WIDTH]
    o = _I_HEADER
    canon = ints[o:o + columns]
    kind = ints[o + columns:o + 2 * columns]
    periodic = ints[o + 2 * columns:o + 3 * columns]      # 0/1 (a comparison would allocate)
    o += 3 * columns
    link_a = ints[o:o + n_links]
    link_b = ints[o + n_links:o + 2 * n_links]
    o += 2 * n_links
    joint_links = as_rows(ints[o:o + n_slots * width], n_slots, width)
    o += n_slots * width
    limited = ints[o:o + columns]
    held = ints[o + columns:o + columns + N_CANONICAL]
    params = floats[0:N_PARAMS]
    max_jump, turn_rad = floats[N_PARAMS], floats[N_PARAMS + 1]
    o = N_PARAMS + 2
    sign = floats[o:o + columns]
    offset = floats[o + columns:o + 2 * columns]
    lower = floats[o + 2 * columns:o + 3 * columns]
    upper = floats[o + 3 * columns:o + 4 * columns]
    return (canon, kind, periodic, link_a, link_b, joint_links, limited, held, params,
            max_jump, turn_rad, sign, offset, lower, upper, o + 4 * columns)


_NO_FACE = np.full(3, np.nan)
_UNKNOWN_HANDS = np.zeros(2, dtype=np.int8)


@_compiled()
def frame_step(points, t, joint_state, hand_state, face, floats, ints, out):
    """:func:`galvvj_step` and :func:`targets_step` of one frame, their fixed arguments and
    state in the buffers of :func:`pack_frame_context`; the targets into ``out``.

    ``joint_state`` (Kinect tracking states, 2 tracked, 1 inferred), ``hand_state`` (left,
    right) and ``face`` (pitch, yaw, roll) may each be None: every finite point tracked, both
    hands unknown, no face angles. Returns False (and computes nothing) where ``points`` is
    not ``(25, 3)`` or ``out`` has not one value per target.
    """
    variant, columns, n_links = ints[_I_VARIANT], ints[_I_COLUMNS], ints[_I_LINKS]
    if (points.shape[0] != N_POINTS or points.shape[1] != 3 or out.shape[0] != columns
            or (joint_state is not None and joint_state.shape[0] != N_POINTS)):
        return False
    # The call's own arguments, borrowed for its duration (kernel_views: no reference counts).
    points, floats, ints, out = borrowed(points), borrowed(floats), borrowed(ints), borrowed(out)
    (canon, kind, periodic, link_a, link_b, joint_links, limited, held, params, max_jump,
     turn_rad, sign, offset, lower, upper, o) = unpack_context(floats, ints, N_CANONICAL)
    state = floats[o:o + STATE_SIZE]
    o += STATE_SIZE
    t_size = T_LINKS + 4 * n_links + columns
    tstate = floats[o:o + t_size]
    o += t_size
    angles = floats[o:o + N_CANONICAL]
    weights = floats[o + N_CANONICAL:o + 2 * N_CANONICAL]
    o += 2 * N_CANONICAL
    frames = floats[o:o + 9 * N_FRAMES].reshape(N_FRAMES, 3, 3)
    o += 9 * N_FRAMES
    human = floats[o:o + columns]
    o += columns
    scratch = as_rows(floats[o:o + 6 * N_POINTS], 2 * N_POINTS, 3)
    o += 6 * N_POINTS
    # Untracked points (and inferred ones under the "hold" policy) are not used.
    p = usable_points(points, joint_state, ints[_I_HOLD_INFERRED] != 0,
                      as_rows(floats[o:o + 3 * N_POINTS], N_POINTS, 3))
    galvvj_step(p, t, variant, params, state, angles, weights, frames, scratch)
    frame_targets(angles, p, face, hand_state, canon, sign, offset, lower, upper, kind,
                  periodic, link_a, link_b, joint_links, max_jump, turn_rad, tstate, human, out,
                  limited, held)
    return True


@_compiled(inline="always")
def frame_targets(angles, p, face, hand_state, canon, sign, offset, lower, upper, kind,
                  periodic, link_a, link_b, joint_links, max_jump, turn_rad, tstate, human,
                  out, limited, held):
    """:func:`targets_step` of a per-frame caller, whose ``face`` and ``hand_state`` may be
    None (no face angles: the head from the points; both hands unknown)."""
    if face is None:
        face_values, use_face = _NO_FACE, False
    else:
        face_values, use_face = face, True
    if hand_state is None:
        targets_step(angles, p, face_values, _UNKNOWN_HANDS, use_face, canon, sign, offset,
                     lower, upper, kind, periodic, link_a, link_b, joint_links, max_jump,
                     turn_rad, tstate, human, out, limited, held)
    else:
        targets_step(angles, p, face_values, hand_state, use_face, canon, sign, offset, lower,
                     upper, kind, periodic, link_a, link_b, joint_links, max_jump, turn_rad,
                     tstate, human, out, limited, held)
