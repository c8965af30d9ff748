"""GA-LVVJ over a robot's own joint axes, compiled (numba): one step per Kinect frame.

The paper places the virtual joints on NAO's axes (Section 3.2) and says the method carries over
to another humanoid by placing them on that robot's axes (Section 3.6). This module does it once
for every robot: the torso segment frames are those of :mod:`imitate_eval.mapping_kernels` (the
same functions, so the torso template and its state are shared), and each limb's angles come
from a few decompositions whose constants :mod:`imitate_eval.limbs` reads from the robot's URDF
(its joint axes and link directions at the zero posture, in the body frame x forward, y left,
z up) and packs into one ``spec`` row per limb, head and waist:

* a *pair* (two joints, one link vector, paper 3.2's mother and child joint): the second angle
  from the invariant ``a1 . u = a1 . R(a2, t2) d`` (the link's angle to the first axis), the
  first by projection onto the plane perpendicular to its axis (Paden-Kahan's subproblems 2
  and 1). NAO's shoulder pitch-roll, elbow yaw-roll and hip roll-pitch are such pairs, and with
  NAO's axes these are the formulas of ``mapping_kernels._side``;
* ``SEQ`` (a limb whose twist joint, the one turning the link about its own axis, follows the
  pair that points it: every arm, iCub's and G1's legs): the pair on the first link, then the
  twist and the bend as a pair on the second link in the first link's frame;
* ``SWING`` (no twist: NAO's leg, HipYawPitch held): the pair, then the bend as the 3-D angle
  between the links, signed by the side the second link lies on (a hyperextension);
* ``FRAME`` (the twist before the pair: Talos's and Romeo's hip yaw): the first link and the
  bend axis (the normal of the two links' plane, the paper's "second child link" of 3.6) fix the
  first link's frame, decomposed on the three axes; near a straight limb the bend axis moves
  only part of the way from its last direction (the continuity rule's weight);
* the feet level (sole normal along the lower torso's z): a linear rule where the ankle axes
  repeat the hip's (NAO, Talos, Romeo: ``AnklePitch = -(HipPitch + KneePitch)``), a pair on the
  sole normal otherwise;
* the head pitch by projection of Neck->Head, the waist as the upper torso's rotation on the
  lower one decomposed on the waist's axes.

Angles are written into role slots (``robot_description.ROLES``), blended with the rules of
:mod:`imitate_eval.continuity` and turned into targets by ``mapping_kernels.targets_step``.
"""

from __future__ import annotations

import math

import numpy as np

from . import mapping_kernels as mk
from .continuity import blend, conditioning_weight, wrap
from .kernel_views import as_rows, borrowed
from .mapping_kernels import (
    P_DEGENERATE,
    P_HYPEREXTENSION,
    P_ILL,
    P_WELL,
    STATE_SIZE,
    TRIVIAL_M,
    _compiled,
    _cross,
    _dot,
    _finite3,
    _mat3,
    _norm,
    _sub,
    _v,
    _write_frame,
)

#: Role slots (``robot_description.ROLES``: NAO's 25 canonical joints, then LHipYaw, RHipYaw and
#: three waist joints).
N_ROLES = 30

#: Limb methods.
ABSENT, SWING, SEQ, FRAME = -1, 0, 1, 2
#: Ankle rules.
ANKLE_NONE, ANKLE_LINEAR, ANKLE_PAIR = 0, 1, 2

# ---- one spec row per block: 4 limbs (left arm, right arm, left leg, right leg), head, waist
BLOCK_LEFT_ARM, BLOCK_RIGHT_ARM, BLOCK_LEFT_LEG, BLOCK_RIGHT_LEG, BLOCK_HEAD, BLOCK_WAIST = range(6)
N_BLOCKS = 6

# A pair's constants (``pair_constants``): A, B, phi, sigma, orthonormal, cos phi, sin phi.
PAIR_SIZE = 7

# Limb row layout (integers are stored as floats).
L_METHOD, L_LEG, L_SIDE = 0, 1, 2
L_S1, L_S2, L_TW, L_B = 3, 4, 5, 6          # role slots, the pair in chain order (-1: none)
L_P0, L_P1, L_P2 = 7, 8, 9                  # Kinect points: link 1 P0->P1, link 2 P1->P2
L_ANKLE, L_A1, L_A2 = 10, 11, 12            # ankle rule and slots (chain order)
L_LIN = 13                                  # 2 ankles x 3 terms x (slot, coefficient)
L_AX = 25                                   # axes s1, s2, tw, b (3 each)
L_D1, L_D2 = 37, 40                         # link directions at the zero posture
L_PAIR1 = 43                                # pair constants: (s1, s2; d1), then (tw, b; d2)
L_PAIR2 = L_PAIR1 + PAIR_SIZE
L_FLEX = L_PAIR2 + PAIR_SIZE                # SWING/FRAME bend: flexion sign,
L_PSI0 = L_FLEX + 1                         # zero-pose angle
L_E = L_PSI0 + 1                            # FRAME: chain axes e1, e2, e3 (9)
L_ESLOT = L_E + 9                           # FRAME: their slots (3)
L_EPAIR = L_ESLOT + 3                       # FRAME: pair constants (e1, e2; e3)
L_EC3 = L_EPAIR + PAIR_SIZE                 # FRAME: T0^T e3, T0^T v3, v3 (3 each)
L_ECV, L_EV3 = L_EC3 + 3, L_EC3 + 6
L_ANK_AX = L_EV3 + 3                        # ankle axes a1, a2 (6), sole normal (3)
L_ANK_PAIR = L_ANK_AX + 9                   # ankle pair constants
SPEC_WIDTH = L_ANK_PAIR + PAIR_SIZE

# Head row: slots, signs that bring the angles to NAO's convention, pitch axis.
H_YAW, H_PITCH, H_PITCH_AXIS = 0, 1, 2       # slots (-1 none), axis (3)
# Waist row: count, slots (3), axes (9), pair constants (e1, e2; e3), v3 (3).
W_COUNT, W_SLOTS, W_AXES, W_PAIR = 0, 1, 4, 13
W_V3 = W_PAIR + PAIR_SIZE

# Extra state after the torso state (``mapping_kernels.STATE_SIZE``): the last role angles and
# each limb's last bend axis (in its parent torso frame).
G_LAST = STATE_SIZE
G_BEND = G_LAST + N_ROLES
ROBOT_STATE_SIZE = G_BEND + 12


def robot_initial_state(initial_roles: np.ndarray, bend_axes: np.ndarray) -> np.ndarray:
    """A fresh state: previous angles ``initial_roles (N_ROLES,)``, bend axes ``(4, 3)``."""
    state = np.zeros(ROBOT_STATE_SIZE)
    state[G_LAST:G_LAST + N_ROLES] = initial_roles
    state[G_BEND:G_BEND + 12] = np.asarray(bend_axes, dtype=np.float64).ravel()
    return state


# --------------------------------------------------------------------------------------------
# Geometry on 3-tuples

@_compiled(inline="always")
def _vec(row, o):
    return (row[o], row[o + 1], row[o + 2])


@_compiled(inline="always")
def _scale(a, s):
    return (a[0] * s, a[1] * s, a[2] * s)


@_compiled(inline="always")
def _axpy(a, s, b):
    """``a + s b``."""
    return (a[0] + s * b[0], a[1] + s * b[1], a[2] + s * b[2])


@_compiled(inline="always")
def _rotate_cs(axis, c, s, v):
    """``R(axis, angle) v`` from the angle's cosine ``c`` and sine ``s`` (Rodrigues)."""
    k = _dot(axis, v) * (1.0 - c)
    w = _cross(axis, v)
    return (v[0] * c + w[0] * s + axis[0] * k, v[1] * c + w[1] * s + axis[1] * k,
            v[2] * c + w[2] * s + axis[2] * k)


@_compiled()
def rotate(axis, angle, v):
    """``R(axis, angle) v`` (Rodrigues; ``axis`` a unit vector)."""
    return _rotate_cs(axis, math.cos(angle), math.sin(angle), v)


@_compiled(inline="always")
def _rotation_matrix(axis, c, s):
    """``R(axis, angle)`` (row-major 9-tuple) from the angle's cosine ``c`` and sine ``s``."""
    x, y, z = axis
    v = 1.0 - c
    return (c + x * x * v, x * y * v - z * s, x * z * v + y * s,
            x * y * v + z * s, c + y * y * v, y * z * v - x * s,
            x * z * v - y * s, y * z * v + x * s, c + z * z * v)


@_compiled(inline="always")
def _frame_times(frame, m):
    """``frame m``: the frame turned by the row-major rotation ``m`` (its own components)."""
    return (_out(frame, (m[0], m[3], m[6])), _out(frame, (m[1], m[4], m[7])),
            _out(frame, (m[2], m[5], m[8])))


@_compiled(inline="always")
def _cos_sin(angle, x, y, h):
    """``(cos, sin)`` of ``angle = atan2(y, x)`` with ``h = |(x, y)|``: ``(x / h, y / h)``
    (no trigonometry) where ``h`` is positive and finite, ``angle``'s own otherwise (atan2 of
    signed zeros is 0 or +-pi)."""
    if 0.0 < h < math.inf:
        return x / h, y / h
    return math.cos(angle), math.sin(angle)


@_compiled(inline="always")
def _atan2_sign(y, x):
    """The sign of ``atan2(y, x)`` (finite ``x``, ``y``) without it: -1, 0 (a signed zero) or
    1."""
    if y > 0.0:
        return 1.0
    if y < 0.0:
        return -1.0
    # y is a zero: atan2 is +-0 towards x >= +0, +-pi towards x <= -0.
    if x > 0.0 or (x == 0.0 and math.copysign(1.0, x) > 0.0):
        return 0.0
    return math.copysign(1.0, y)


@_compiled()
def _in(frame, v):
    """The components of ``v`` (camera) in ``frame`` (three axes in camera coordinates)."""
    return (_dot(frame[0], v), _dot(frame[1], v), _dot(frame[2], v))


@_compiled()
def _out(frame, c):
    """The camera vector whose components in ``frame`` are ``c``."""
    x, y, z = frame
    return (x[0] * c[0] + y[0] * c[1] + z[0] * c[2], x[1] * c[0] + y[1] * c[1] + z[1] * c[2],
            x[2] * c[0] + y[2] * c[1] + z[2] * c[2])


@_compiled()
def _rotated_frame(frame, axis, angle):
    """``frame R(axis, angle)``: the frame turned about ``axis`` (its own components)."""
    return _frame_times(frame, _rotation_matrix(axis, math.cos(angle), math.sin(angle)))


@_compiled()
def _perp(a, v):
    """``v`` without its component along the unit vector ``a``."""
    return _axpy(v, -_dot(a, v), a)


@_compiled()
def subproblem1(a, v, u):
    """The angle about the unit axis ``a`` that turns ``v`` towards ``u``, by projection onto
    the plane perpendicular to ``a`` (Paden-Kahan subproblem 1)."""
    vp, up = _perp(a, v), _perp(a, u)
    return math.atan2(_dot(a, _cross(vp, up)), _dot(vp, up))


@_compiled(inline="always")
def _constants(row, o):
    """A pair's constants ``row[o:o + PAIR_SIZE]`` as a tuple (floats, not an array view)."""
    return (row[o], row[o + 1], row[o + 2], row[o + 3], row[o + 4], row[o + 5], row[o + 6])


@_compiled()
def _pair(a1, a2, d, constants, u):
    """:func:`pair` on its constants as a tuple, with both angles' cosines and sines:
    ``(t1, t2, sine, cos t1, sin t1, cos t2, sin t2)``, these from the vectors the angles are
    read from (``t2 = phi + sigma delta``: the sum formulas with ``cos phi``, ``sin phi``)."""
    big_a, big_b, phi, sigma, ortho, c_phi, s_phi = constants
    up = _perp(a1, u)
    k = _dot(a1, u)
    perp = _norm(up)
    u_norm = _norm(u)
    if ortho != 0.0:
        delta = math.atan2(perp, k)
        c_delta, s_delta = _cos_sin(delta, k, perp, u_norm)
    else:
        c_delta = min(max((k / u_norm - big_a) / big_b, -1.0), 1.0)
        delta = math.acos(c_delta)
        s_delta = math.sqrt(1.0 - c_delta * c_delta)
    t2 = phi + sigma * delta
    if not -math.pi <= t2 <= math.pi:
        t2 = wrap(t2)
    c2 = c_phi * c_delta - s_phi * sigma * s_delta
    s2 = s_phi * c_delta + c_phi * sigma * s_delta
    v = _rotate_cs(a2, c2, s2, d)
    vp = _perp(a1, v)
    y, x = _dot(a1, _cross(vp, up)), _dot(vp, up)
    t1 = math.atan2(y, x)
    c1, s1 = _cos_sin(t1, x, y, math.sqrt(x * x + y * y))
    return t1, t2, perp / u_norm, c1, s1, c2, s2


@_compiled()
def pair(a1, a2, d, row, o, u):
    """``(t1, t2, sine)`` with ``R(a1, t1) R(a2, t2) d`` along ``u`` (subproblem 2): ``t2`` from
    ``a1 . u = A + B cos(t2 - phi)`` on the branch ``sigma`` (constants ``row[o:o + 7]``,
    :func:`imitate_eval.limbs.pair_constants`), ``t1`` by projection; ``sine`` is ``u``'s sine
    from ``a1`` (``t1``'s conditioning). A ``u`` out of reach (tilted axes) gets the nearest
    reachable direction."""
    t1, t2, sine, _, _, _, _ = _pair(a1, a2, d, _constants(row, o), u)
    return t1, t2, sine


@_compiled(inline="always")
def _cos_sin_if(value, angle, c, s):
    """``(c, s)``, the cosine and sine of ``angle``, where ``value`` is ``angle``; ``value``'s
    own otherwise (a blended or kept angle)."""
    if value == angle:
        return c, s
    return math.cos(value), math.sin(value)


@_compiled(inline="always")
def _rotation_cols(frame, a1, c1, s1, a2, c2, s2):
    """``frame R(a1, t1) R(a2, t2)`` (axes in the frame's own components), from the angles'
    cosines and sines."""
    return _frame_times(frame, _mat3(_rotation_matrix(a1, c1, s1),
                                     _rotation_matrix(a2, c2, s2)))


@_compiled()
def euler3(e1, e2, e3, row, o, v3, target_e3, target_v3):
    """``(t1, t2, t3)`` of ``R = R(e1, t1) R(e2, t2) R(e3, t3)`` from ``R e3`` and ``R v3``
    (``v3`` perpendicular to ``e3``): the pair on ``e3``, then ``t3`` by projection."""
    t1, t2, _, c1, s1, c2, s2 = _pair(e1, e2, e3, _constants(row, o), target_e3)
    back = _rotate_cs(e2, c2, -s2, _rotate_cs(e1, c1, -s1, target_v3))
    return t1, t2, subproblem1(e3, v3, back)


@_compiled()
def _twist_of(axis, m):
    """The angle about the unit ``axis`` of the rotation ``m`` (row-major (9,)): its swing-twist
    decomposition, ``2 atan2(axis . s, 1 + trace)`` with ``s`` the skew part."""
    s = (m[7] - m[5], m[2] - m[6], m[3] - m[1])
    return wrap(2.0 * math.atan2(_dot(axis, s), 1.0 + m[0] + m[4] + m[8]))


# --------------------------------------------------------------------------------------------
# One limb

@_compiled()
def _bend_sign_and_axis(u, w, flex):
    """The bend between the links ``u`` and ``w`` (3-D angle, rad) and its axis
    ``flex * unit(u x w)`` (NaN where the limb is straight)."""
    n = _cross(u, w)
    length = _norm(n)
    bend = math.atan2(length, _dot(u, w))
    if not length > 0.0:
        return bend, (math.nan, math.nan, math.nan), 0.0
    return bend, _scale(n, flex / length), length / (_norm(u) * _norm(w))


@_compiled(inline="always")
def _set(angles, weights, slot, value, weight):
    if slot >= 0:
        angles[slot] = value
        weights[slot] = weight


@_compiled(inline="always")
def _limb(p, parent, row, block, params, state, angles, weights, frames_out):
    """The angles of one limb into ``angles``/``weights``; its first link's frame (the frame
    after the pair that points it) into ``frames_out``."""
    method = int(row[L_METHOD])
    if method == ABSENT:
        return
    ds, ill, well = params[P_DEGENERATE], params[P_ILL], params[P_WELL]
    last = state[G_LAST:G_LAST + N_ROLES]
    s1, s2, tw, b = int(row[L_S1]), int(row[L_S2]), int(row[L_TW]), int(row[L_B])
    a_s1, a_s2 = _vec(row, L_AX), _vec(row, L_AX + 3)
    a_tw, a_b = _vec(row, L_AX + 6), _vec(row, L_AX + 9)
    d1, d2 = _vec(row, L_D1), _vec(row, L_D2)
    link1_cam = _sub(_v(p, int(row[L_P1])), _v(p, int(row[L_P0])))
    link2_cam = _sub(_v(p, int(row[L_P2])), _v(p, int(row[L_P1])))
    u = _in(parent, link1_cam)
    w = _in(parent, link2_cam)
    u_ok = _finite3(u) and _norm(link1_cam) > TRIVIAL_M
    w_ok = _finite3(w) and _norm(link2_cam) > TRIVIAL_M
    leg = row[L_LEG] != 0.0
    bend_slot = G_BEND + 3 * (block - BLOCK_LEFT_ARM)

    if method == FRAME:
        # The first link's frame from u and the bend axis n, decomposed on the three axes.
        bend, n_meas, sine = _bend_sign_and_axis(u, w, row[L_FLEX])
        n_last = (state[bend_slot], state[bend_slot + 1], state[bend_slot + 2])
        wn = conditioning_weight(sine, ill, well, ds) if (u_ok and w_ok) else 0.0
        if wn > 0.0 and _dot(n_meas, n_last) < 0.0 and bend <= params[P_HYPEREXTENSION]:
            n_meas = _scale(n_meas, -1.0)          # a hyperextended knee: the axis stays
        e_slots = (int(row[L_ESLOT]), int(row[L_ESLOT + 1]), int(row[L_ESLOT + 2]))
        if u_ok:
            uu = _scale(u, 1.0 / _norm(u))
            base = _perp(uu, n_last)
            if wn > 0.0:
                base = _axpy(_scale(base, 1.0 - wn), wn, _perp(uu, n_meas))
            length = _norm(base)
            if not length > 1e-9:            # the last axis along the link: any normal
                base = _perp(uu, _cross(uu, (0.0, 0.0, 1.0)))
                length = _norm(base)
            n = _scale(base, 1.0 / length)
            m = _cross(uu, n)
            c3, cv = _vec(row, L_EC3), _vec(row, L_ECV)
            target_e3 = _axpy(_axpy(_scale(uu, c3[0]), c3[1], n), c3[2], m)
            target_v3 = _axpy(_axpy(_scale(uu, cv[0]), cv[1], n), cv[2], m)
            e1, e2, e3 = _vec(row, L_E), _vec(row, L_E + 3), _vec(row, L_E + 6)
            t = euler3(e1, e2, e3, row, L_EPAIR, _vec(row, L_EV3), target_e3, target_v3)
            for k in range(3):
                # The axis itself moved only part of the way: the angles are its own.
                _set(angles, weights, e_slots[k], t[k], wn if e_slots[k] == tw else 1.0)
            for i in range(3):
                state[bend_slot + i] = n[i]
        else:
            for k in range(3):
                _set(angles, weights, e_slots[k], last[e_slots[k]], 0.0)
        frame = parent
        for k in range(3):
            if e_slots[k] >= 0:
                frame = _rotated_frame(frame, _vec(row, L_E + 3 * k), angles[e_slots[k]])
        _write_frame(frames_out, 5 + block, frame)
        # The bend by projection onto its own plane, in the frame the three joints leave.
        if b >= 0:
            bw = 1.0 if (u_ok and w_ok) else 0.0
            value = subproblem1(a_b, d2, _in(frame, link2_cam)) if bw > 0.0 else last[b]
            _set(angles, weights, b, blend(last[b], value, bw), bw)
        _ankles(row, angles, weights)
        return

    # SWING and SEQ: the pair on the first link.
    t1, t2, sine, c1, sn1, c2, sn2 = _pair(a_s1, a_s2, d1, _constants(row, L_PAIR1), u)
    w1 = conditioning_weight(sine, ill, well, ds) if u_ok else 0.0
    w2 = 1.0 if u_ok else 0.0
    _set(angles, weights, s1, blend(last[s1], t1, w1), w1)
    _set(angles, weights, s2, blend(last[s2], t2, w2), w2)
    c1, sn1 = _cos_sin_if(angles[s1], t1, c1, sn1)
    c2, sn2 = _cos_sin_if(angles[s2], t2, c2, sn2)
    frame = _rotation_cols(parent, a_s1, c1, sn1, a_s2, c2, sn2)
    _write_frame(frames_out, 5 + block, frame)
    w_local = _in(frame, link2_cam)
    if method == SEQ:
        # The twist and the bend, a pair on the second link in the first link's frame.
        consts = _constants(row, L_PAIR2)
        ty, tb, sine2, _, _, _, _ = _pair(a_tw, a_b, d2, consts, w_local)
        if leg and w_ok and u_ok:
            raw = math.atan2(_norm(_cross(link1_cam, link2_cam)), _dot(link1_cam, link2_cam))
            if raw <= params[P_HYPEREXTENSION] and abs(wrap(ty - last[tw])) > 0.5 * math.pi:
                # A hyperextended knee: the other branch keeps the thigh's twist.
                alt = (consts[0], consts[1], consts[2], -consts[3], consts[4], consts[5],
                       consts[6])
                ty, tb, sine2, _, _, _, _ = _pair(a_tw, a_b, d2, alt, w_local)
        wy = conditioning_weight(sine2, ill, well, ds) if w_ok else 0.0
        wb = 1.0 if w_ok else 0.0
        _set(angles, weights, tw, blend(last[tw], ty, wy), wy)
        _set(angles, weights, b, blend(last[b], tb, wb), wb)
    else:
        # SWING: the 3-D bend, negative where the second link lies behind the first's bend
        # direction by less than the hyperextension limit.
        flex, psi0 = row[L_FLEX], row[L_PSI0]
        bend = math.atan2(_norm(_cross(link1_cam, link2_cam)), _dot(link1_cam, link2_cam))
        present = (math.isfinite(bend) and _finite3(w_local) and _norm(link2_cam) > TRIVIAL_M
                   and _norm(link1_cam) > TRIVIAL_M)
        # The sign of the second link's angle about the bend axis (atan2's, without it; only
        # where the link is present, so finite).
        proj = _atan2_sign(_dot(a_b, _cross(d1, w_local)), _dot(d1, w_local)) if present else 0.0
        backwards = flex * proj < 0.0 and bend <= params[P_HYPEREXTENSION]
        wb = 1.0 if present else 0.0
        value = flex * (-bend if backwards else bend) - psi0
        _set(angles, weights, b, blend(last[b], value, wb), wb)
    _ankles(row, angles, weights)


@_compiled(inline="always")
def _ankles(row, angles, weights):
    """The feet level: each ankle joint from the leg's angles (``L_ANKLE`` rule)."""
    rule = int(row[L_ANKLE])
    if rule == ANKLE_NONE:
        return
    slots = (int(row[L_A1]), int(row[L_A2]))
    if rule == ANKLE_LINEAR:
        for k in range(2):
            total = 0.0
            weight = 1.0
            first = True
            for term in range(3):
                o = L_LIN + 6 * k + 2 * term
                slot = int(row[o])
                if slot < 0:
                    continue
                value = row[o + 1] * angles[slot]
                total = value if first else total + value
                first = False
                weight = min(weight, weights[slot])
            _set(angles, weights, slots[k], -total, weight)
        return
    # ANKLE_PAIR: the sole normal along the lower torso's z: the leg's rotation up to the ankle
    # undone on the normal, then a pair on the two ankle axes.
    target = (0.0, 0.0, 1.0)
    weight = 1.0
    order = (int(row[L_ESLOT]), int(row[L_ESLOT + 1]), int(row[L_ESLOT + 2]))
    method = int(row[L_METHOD])
    if method == FRAME:
        chain_slots = (order[0], order[1], order[2], int(row[L_B]))
        chain_axes = (_vec(row, L_E), _vec(row, L_E + 3), _vec(row, L_E + 6),
                      _vec(row, L_AX + 9))
    else:
        chain_slots = (int(row[L_S1]), int(row[L_S2]), int(row[L_TW]), int(row[L_B]))
        chain_axes = (_vec(row, L_AX), _vec(row, L_AX + 3), _vec(row, L_AX + 6),
                      _vec(row, L_AX + 9))
    for k in range(4):      # M^T z: the first joint's rotation undone first
        slot = chain_slots[k]
        if slot >= 0:
            target = rotate(chain_axes[k], -angles[slot], target)
            weight = min(weight, weights[slot])
    t1, t2, _ = pair(_vec(row, L_ANK_AX), _vec(row, L_ANK_AX + 3), _vec(row, L_ANK_AX + 6), row,
                     L_ANK_PAIR, target)
    _set(angles, weights, slots[0], t1, weight)
    _set(angles, weights, slots[1], t2, weight)


# --------------------------------------------------------------------------------------------
# One frame

@_compiled()
def _mean_lower(ll, rl):
    x_sum = (ll[0][0] + rl[0][0], ll[0][1] + rl[0][1], ll[0][2] + rl[0][2])
    x = _scale(x_sum, 1.0 / _norm(x_sum))
    z = ll[2]
    return (x, _cross(z, x), z)


@_compiled(inline="always")
def _waist(row, head, lower, state, angles, weights):
    count = int(row[W_COUNT])
    if count == 0:
        return
    last = state[G_LAST:G_LAST + N_ROLES]
    ok = _finite3(head[0]) and _finite3(lower[0]) and _finite3(head[2]) and _finite3(lower[2])
    slots = (int(row[W_SLOTS]), int(row[W_SLOTS + 1]), int(row[W_SLOTS + 2]))
    if not ok:
        for k in range(count):
            _set(angles, weights, slots[k], last[slots[k]], 0.0)
        return
    # The upper torso's rotation in the lower torso's frame, row-major.
    m = np.empty(9)
    for i in range(3):
        for j in range(3):
            m[3 * i + j] = _dot(lower[i], head[j])
    axes = (_vec(row, W_AXES), _vec(row, W_AXES + 3), _vec(row, W_AXES + 6))
    if count == 3:
        t = euler3(axes[0], axes[1], axes[2], row, W_PAIR, _vec(row, W_V3),
                   (m[0] * axes[2][0] + m[1] * axes[2][1] + m[2] * axes[2][2],
                    m[3] * axes[2][0] + m[4] * axes[2][1] + m[5] * axes[2][2],
                    m[6] * axes[2][0] + m[7] * axes[2][1] + m[8] * axes[2][2]),
                   (m[0] * row[W_V3] + m[1] * row[W_V3 + 1] + m[2] * row[W_V3 + 2],
                    m[3] * row[W_V3] + m[4] * row[W_V3 + 1] + m[5] * row[W_V3 + 2],
                    m[6] * row[W_V3] + m[7] * row[W_V3 + 1] + m[8] * row[W_V3 + 2]))
        for k in range(3):
            _set(angles, weights, slots[k], t[k], 1.0)
        return
    # One or two axes: the twist about each in turn (exact for R(a1, t1) R(a2, t2)).
    for k in range(count):
        angle = _twist_of(axes[k], m)
        _set(angles, weights, slots[k], angle, 1.0)
        # m <- R(a_k, -angle) m
        cols = (rotate(axes[k], -angle, (m[0], m[3], m[6])),
                rotate(axes[k], -angle, (m[1], m[4], m[7])),
                rotate(axes[k], -angle, (m[2], m[5], m[8])))
        for j in range(3):
            for i in range(3):
                m[3 * i + j] = cols[j][i]


@_compiled()
def robot_step(p, t, variant, params, spec, state, angles, weights, frames_out, scratch):
    """GA-LVVJ of one frame on a robot's axes.

    Args:
        p: ``(25, 3)`` the frame's points (camera metres, NaN where not to be used).
        t: its time (s).
        variant: ``mapping_kernels.SEGMENTED``, ``SINGLE`` or ``WORLD``.
        params: the ``mapping_kernels.P_*`` parameters.
        spec: ``(N_BLOCKS, SPEC_WIDTH)`` the robot's constants (``limbs.RobotStructure``).
        state: :data:`ROBOT_STATE_SIZE` floats carried from frame to frame.
        angles, weights: ``(N_ROLES,)`` out (roles the robot lacks or holds: 0 with weight 1).
        frames_out: ``(9, 3, 3)`` out, the frames of ``mapping._FRAME_KEYS``.
        scratch: ``(50, 3)`` floats the step may overwrite (``mapping_kernels.step_points``:
            the torso template's and the limb fit's points, and the torso frames).
    """
    for i in range(N_ROLES):
        angles[i] = 0.0
        weights[i] = 1.0
    pl, lu, ru, ll, rl, head = mk.step_points(p, t, variant, params, state, scratch)
    _write_frame(frames_out, 0, lu)
    _write_frame(frames_out, 1, ru)
    _write_frame(frames_out, 2, ll)
    _write_frame(frames_out, 3, rl)
    _write_frame(frames_out, 4, head)
    parents = (lu, ru, ll, rl)
    for block in range(4):
        _limb(pl, parents[block], spec[block], block, params, state, angles, weights,
              frames_out)
    _head_and_waist(p, spec, head, ll, rl, params, state, angles, weights)


@_compiled(inline="always")
def _head_and_waist(p, spec, head, ll, rl, params, state, angles, weights):
    """The head pitch and the waist of :func:`robot_step`, then the angles kept as the last."""
    ds = params[P_DEGENERATE]
    # Head pitch from Neck->Head in the head frame, by projection about the pitch axis (NAO's
    # convention: forward tilt positive; the robot column's sign turns it into the robot's).
    hrow = spec[BLOCK_HEAD]
    pitch_slot = int(hrow[H_PITCH])
    if pitch_slot >= 0:
        vec = _in(head, _sub(_v(p, mk.HEAD), _v(p, mk.NECK)))
        axis = _vec(hrow, H_PITCH_AXIS)
        present = _finite3(vec) and _norm(vec) > TRIVIAL_M
        w = (conditioning_weight(_norm(_perp(axis, vec)) / _norm(vec), params[P_ILL],
                                 params[P_WELL], ds) if present else 0.0)
        value = subproblem1(axis, (0.0, 0.0, 1.0), vec) if present else 0.0
        angles[pitch_slot] = blend(state[G_LAST + pitch_slot], value, w)
        weights[pitch_slot] = w
    _waist(spec[BLOCK_WAIST], head, _mean_lower(ll, rl), state, angles, weights)
    for i in range(N_ROLES):
        state[G_LAST + i] = angles[i]


@_compiled()
def robot_batch(points, times, variant, params, spec, state, angles, weights, frames_out):
    """:func:`robot_step` over ``points (n, 25, 3)``; ``state`` carried in and left at the end."""
    scratch = np.empty((2 * mk.N_POINTS, 3))
    for k in range(points.shape[0]):
        robot_step(points[k], times[k], variant, params, spec, state, angles[k], weights[k],
                   frames_out[k], scratch)


@_compiled()
def robot_map_batch(points, times, variant, params, spec, state, face, hands, use_face, canon,
                    sign, offset, lower, upper, kind, periodic, link_a, link_b, joint_links,
                    max_jump, turn_rad, tstate, angles, weights, frames_out, human, target,
                    limited, held):
    """:func:`robot_step` and ``mapping_kernels.targets_step`` over every frame."""
    # The call's own arguments, borrowed for its duration (kernel_views: the row views of
    # every frame then cost no reference counts).
    (points, times, params, spec, state, face, hands, canon, sign, offset, lower, upper, kind,
     periodic, link_a, link_b, joint_links, tstate, angles, weights, frames_out, human, target,
     limited, held) = (
        borrowed(points), borrowed(times), borrowed(params), borrowed(spec), borrowed(state),
        borrowed(face), borrowed(hands), borrowed(canon), borrowed(sign), borrowed(offset),
        borrowed(lower), borrowed(upper), borrowed(kind), borrowed(periodic), borrowed(link_a),
        borrowed(link_b), borrowed(joint_links), borrowed(tstate), borrowed(angles),
        borrowed(weights), borrowed(frames_out), borrowed(human), borrowed(target),
        borrowed(limited), borrowed(held))
    scratch = np.empty((2 * mk.N_POINTS, 3))
    for k in range(points.shape[0]):
        robot_step(points[k], times[k], variant, params, spec, state, angles[k], weights[k],
                   frames_out[k], scratch)
        mk.targets_step(angles[k], points[k], face[k], hands[k], use_face, canon, sign, offset,
                        lower, upper, kind, periodic, link_a, link_b, joint_links, max_jump,
                        turn_rad, tstate, human[k], target[k], limited[k], held[k])


def pack_robot_context(variant, params, spec, state, canon, sign, offset, lower, upper, kind,
                       periodic, link_a, link_b, joint_links, max_jump, turn_rad, tstate,
                       hold_inferred=False):
    """``(floats, ints)``: what :func:`robot_frame_step` keeps from frame to frame, with every
    scratch array of a step (the layout of ``mapping_kernels.pack_frame_context``, the robot's
    ``spec`` after the limits). ``hold_inferred``: inferred points are not used."""
    columns, n_links, width = len(canon), len(link_a), joint_links.shape[1]
    flags = np.zeros(columns + mk.N_CANONICAL)          # limited, held (as 0/1)
    ints = np.concatenate([[variant, columns, n_links, width, int(hold_inferred)], canon, kind,
                           periodic, link_a, link_b, joint_links.ravel(), flags]).astype(np.int64)
    scratch = np.zeros(2 * N_ROLES + 9 * mk.N_FRAMES + columns + 3 * 3 * mk.N_POINTS)
    floats = np.concatenate([params, [max_jump, turn_rad], sign, offset, lower, upper,
                             np.ravel(spec), state, tstate, scratch]).astype(np.float64)
    return floats, ints


@_compiled()
def robot_frame_step(points, t, joint_state, hand_state, face, floats, ints, out):
    """:func:`robot_step` and ``targets_step`` of one frame, their fixed arguments and state in
    the buffers of :func:`pack_robot_context`; the targets into ``out``. ``joint_state``,
    ``hand_state`` and ``face`` may each be None (``mapping_kernels.frame_step``). Returns
    False (and computes nothing) where ``points`` is not ``(25, 3)`` or ``out`` has not one
    value per target."""
    variant, columns = ints[0], ints[1]
    if (points.shape[0] != mk.N_POINTS or points.shape[1] != 3 or out.shape[0] != columns
            or (joint_state is not None and joint_state.shape[0] != mk.N_POINTS)):
        return False
    # The call's own arguments, borrowed for its duration (kernel_views: no reference counts).
    points, floats, ints, out = borrowed(points), borrowed(floats), borrowed(ints), borrowed(out)
    (canon, kind, periodic, link_a, link_b, joint_links, limited, held, params, max_jump,
     turn_rad, sign, offset, lower, upper, spec, state, tstate, angles, weights, frames, human,
     scratch, o) = unpack_robot_context(floats, ints)
    p = mk.usable_points(points, joint_state, ints[4] != 0,
                         as_rows(floats[o:o + 3 * mk.N_POINTS], mk.N_POINTS, 3))
    robot_step(p, t, variant, params, spec, state, angles, weights, frames, scratch)
    mk.frame_targets(angles, p, face, hand_state, canon, sign, offset, lower, upper, kind,
                     periodic, link_a, link_b, joint_links, max_jump, turn_rad, tstate, human,
                     out, limited, held)
    return True


@_compiled(inline="always")
def unpack_robot_context(floats, ints):
    """Views of a per-frame context (:func:`pack_robot_context`): those of
    ``mapping_kernels.unpack_context``, then the robot's spec, the step's and the targets'
    state, the angle, weight, frame, human-angle and point scratch, and the offset in
    ``floats`` of the usable points' buffer."""
    columns, n_links = ints[1], ints[2]
    (canon, kind, periodic, link_a, link_b, joint_links, limited, held, params, max_jump,
     turn_rad, sign, offset, lower, upper, o) = mk.unpack_context(floats, ints, N_ROLES)
    spec = as_rows(floats[o:o + N_BLOCKS * SPEC_WIDTH], N_BLOCKS, SPEC_WIDTH)
    o += N_BLOCKS * SPEC_WIDTH
    state = floats[o:o + ROBOT_STATE_SIZE]
    o += ROBOT_STATE_SIZE
    t_size = mk.T_LINKS + 4 * n_links + columns
    tstate = floats[o:o + t_size]
    o += t_size
    angles = floats[o:o + N_ROLES]
    weights = floats[o + N_ROLES:o + 2 * N_ROLES]
    o += 2 * N_ROLES
    frames = floats[o:o + 9 * mk.N_FRAMES].reshape(mk.N_FRAMES, 3, 3)
    o += 9 * mk.N_FRAMES
    human = floats[o:o + columns]
    o += columns
    scratch = as_rows(floats[o:o + 6 * mk.N_POINTS], 2 * mk.N_POINTS, 3)
    o += 6 * mk.N_POINTS
    return (canon, kind, periodic, link_a, link_b, joint_links, limited, held, params,
            max_jump, turn_rad, sign, offset, lower, upper, spec, state, tstate, angles,
            weights, frames, human, scratch, o)
