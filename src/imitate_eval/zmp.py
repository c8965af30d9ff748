"""The dynamic side of balance, as evaluation: the zero-moment point (ZMP) of the simulated robot.

The balancer is quasi-static (paper section 5): it keeps the ground projection of the centre of
mass (COM) inside the support polygon and ignores inertia. A real robot moving through the same
configurations feels the accelerations of its COM; on flat ground, the cart-table model (Kajita
et al. 2003, "Biped walking pattern generation by using preview control of zero-moment point",
ICRA: the whole mass at the COM, its height taken as constant over one instant) puts the ZMP at

    zmp_xy = com_xy - (com_z / g) * com_acc_xy,        g = 9.81 m/s^2,

with ``com_z`` the COM height above the ground (the soles rest on z = 0). A ZMP outside the
support polygon means the feet would have to pull on the ground, i.e. the real robot would tip
over an edge of its feet: this module says how often and by how far, it does not change the
simulation.

The COM acceleration comes from the frame times (central differences on nonuniform spacing, exact
for a COM moving at constant acceleration). Walking frames get no ZMP (NaN): during a walk the
simulation moves the whole robot along the ground kinematically, a stand-in for the robot's own
walking controller, whose ZMP is that controller's business; each run of non-walking frames is
differentiated on its own, so no difference spans a walk. Mode switches (double -> single
support and back) are continuous motions and are differentiated across. At the first and last
frame of a run, the acceleration is that of the parabola through its first (last) three frames;
a run shorter than three frames gets NaN.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

#: Standard gravity of the cart-table model, m/s^2.
GRAVITY_M_S2 = 9.81

#: The modes whose frames get a ZMP (walking is excluded, see the module docstring).
ZMP_MODES = ("double", "switch", "single")

#: frames.parquet columns this module adds (world frame of ``com_*_m``; margin > 0 inside).
ZMP_COLUMNS = ("zmp_x_m", "zmp_y_m", "zmp_margin_m")


def dynamic_segments(mode: Sequence[Any]) -> np.ndarray:
    """``(n,)`` int: the index of each frame's run of consecutive non-walking frames, -1 for
    walking frames (those get no ZMP)."""
    modes = np.asarray(list(mode), dtype=object)
    included = np.isin(modes, ZMP_MODES)
    if modes.size == 0:
        return np.zeros(0, dtype=np.int64)
    starts = included & np.r_[True, ~included[:-1]]
    return np.where(included, np.cumsum(starts) - 1, -1).astype(np.int64)


def com_acceleration(time_s: np.ndarray, com_m: np.ndarray,
                     segment: np.ndarray | None = None) -> np.ndarray:
    """Second time derivative of a trajectory sampled at nonuniform times.

    Args:
        time_s: ``(n,)`` strictly increasing times, s.
        com_m: ``(n, d)`` positions (any d), m.
        segment: ``(n,)`` run index per frame (default: one run); differences never span two
            runs, and frames of run -1 get NaN.

    Returns:
        ``(n, d)`` accelerations, m/s^2. Inside a run, with ``h1 = t[i] - t[i-1]`` and
        ``h2 = t[i+1] - t[i]``, the second derivative of the parabola through the three frames,
        ``2 ((x[i+1] - x[i]) / h2 - (x[i] - x[i-1]) / h1) / (h1 + h2)``; at a run's first and last
        frame the value of its neighbour (the same parabola); NaN in runs shorter than 3 frames.
    """
    t = np.asarray(time_s, dtype=float)
    x = np.asarray(com_m, dtype=float)
    if x.ndim != 2 or len(x) != len(t):
        raise ValueError(f"positions must have shape ({len(t)}, d), got {x.shape}")
    n = len(t)
    seg = np.zeros(n, dtype=np.int64) if segment is None else np.asarray(segment, dtype=np.int64)
    acc = np.full(x.shape, np.nan)
    if n < 3:
        return acc
    h1 = (t[1:-1] - t[:-2])[:, None]
    h2 = (t[2:] - t[1:-1])[:, None]
    central = 2.0 * ((x[2:] - x[1:-1]) / h2 - (x[1:-1] - x[:-2]) / h1) / (h1 + h2)
    same = (seg[:-2] == seg[1:-1]) & (seg[1:-1] == seg[2:]) & (seg[1:-1] >= 0)
    acc[1:-1][same] = central[same]
    # A run's first frame takes the parabola of its first three frames, i.e. the next frame's
    # central value; likewise its last frame. Runs of one or two frames have no such parabola.
    first = np.flatnonzero((seg >= 0) & np.r_[True, seg[1:] != seg[:-1]])
    last = np.flatnonzero((seg >= 0) & np.r_[seg[:-1] != seg[1:], True])
    long_run = last - first >= 2
    acc[first[long_run]] = acc[first[long_run] + 1]
    acc[last[long_run]] = acc[last[long_run] - 1]
    return acc


def cart_table_zmp(time_s: np.ndarray, com_m: np.ndarray, segment: np.ndarray | None = None,
                   gravity_m_s2: float = GRAVITY_M_S2) -> np.ndarray:
    """``(n, 2)`` ZMP on the ground (z = 0) of the cart-table model, m.

    Args:
        time_s: ``(n,)`` strictly increasing frame times, s.
        com_m: ``(n, 3)`` COM positions, z the height above the ground, m.
        segment: ``(n,)`` run index per frame (see :func:`com_acceleration`), -1: no ZMP.
        gravity_m_s2: g.

    Returns:
        ``com_xy - com_z / g * com_acc_xy`` per frame; NaN where the acceleration is unknown.
        A static COM gives its own ground projection.
    """
    com = np.asarray(com_m, dtype=float)
    if com.ndim != 2 or com.shape[1] != 3:
        raise ValueError(f"COM positions must have shape (n, 3), got {com.shape}")
    acc = com_acceleration(time_s, com[:, :2], segment)
    return com[:, :2] - (com[:, 2:3] / gravity_m_s2) * acc


def signed_distances(polygons: Sequence[Any], points_xy_m: np.ndarray) -> np.ndarray:
    """``(n,)`` signed distance of each frame's point to that frame's polygon (> 0 inside), m.

    ``polygons`` holds one :class:`~imitate_eval.balance.SupportPolygon` (or None: NaN) per
    frame; NaN points give NaN.
    """
    from .qp_kernels import point_signed_distance  # compiled: one call per frame

    points = np.asarray(points_xy_m, dtype=float)
    out = np.full(len(points), np.nan)
    for i, (polygon, (x, y)) in enumerate(zip(polygons, points.tolist(), strict=True)):
        if polygon is not None:
            out[i] = point_signed_distance(polygon.vertices_m, polygon.normals,
                                           polygon.offsets_m, x, y)
    return out


def zmp_columns(time_s: np.ndarray, mode: Sequence[Any], com_m: np.ndarray,
                polygons: Sequence[Any]) -> dict[str, np.ndarray]:
    """The frames.parquet ZMP columns (:data:`ZMP_COLUMNS`) of one run.

    Args:
        time_s: ``(n,)`` frame times, s.
        mode: ``(n,)`` frame modes (walking frames get NaN).
        com_m: ``(n, 3)`` world COM of the simulated robot, m.
        polygons: each frame's support polygon (world x-y), as the balancer had it.
    """
    zmp = cart_table_zmp(time_s, com_m, dynamic_segments(mode))
    return {"zmp_x_m": zmp[:, 0], "zmp_y_m": zmp[:, 1],
            "zmp_margin_m": signed_distances(polygons, zmp)}


def run_zmp_columns(frames: pd.DataFrame, robot, kind: str,
                    q_batch: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """:func:`zmp_columns` of a frames table (``time_s``, ``mode``, ``support``, ``com_*_m``,
    the robot's configuration; or a mapping of those columns, with ``q_batch``), the support
    polygons rebuilt by :func:`imitate_eval.replay.replay` with the run's polygon ``kind``;
    ``q_batch`` (n, nq) when already at hand."""
    from .replay import replay

    polygons = replay(frames, robot, kind, q_batch, keypoints=False).polygons
    com = np.column_stack([np.asarray(frames[f"com_{axis}_m"], dtype=float) for axis in "xyz"])
    return zmp_columns(np.asarray(frames["time_s"], dtype=float), frames["mode"], com, polygons)


def _runs(mask: np.ndarray) -> int:
    """Number of runs of consecutive True values."""
    mask = np.asarray(mask, dtype=bool)
    return int(np.count_nonzero(mask & np.r_[True, ~mask[:-1]])) if mask.size else 0


def zmp_summary(frames: pd.DataFrame) -> dict[str, Any]:
    """summary.json figures of the ZMP columns of a frames table (or a mapping of its columns).

    Frames with an ``evaluated`` column that is false (the robot settling from its initial
    posture) are left out, as are frames without a ZMP (walking).

    Returns:
        ``zmp_frames`` (frames with a ZMP), ``zmp_outside_support_frames`` (those whose ZMP is
        outside the support polygon), ``zmp_outside_support_episodes`` (runs of such frames),
        ``min_zmp_margin_m`` (signed, < 0 outside; None without any ZMP),
        ``max_zmp_outside_m`` (the farthest the ZMP got outside, 0 when it never left) and
        ``max_zmp_outside_time_s`` (when; None when it never left).
    """
    margin = np.asarray(frames["zmp_margin_m"], dtype=float)
    used = np.isfinite(margin)
    if "evaluated" in frames:
        used &= np.asarray(frames["evaluated"], dtype=bool)
    outside = used & (margin < 0)
    summary: dict[str, Any] = {
        "zmp_frames": int(np.count_nonzero(used)),
        "zmp_outside_support_frames": int(np.count_nonzero(outside)),
        "zmp_outside_support_episodes": _runs(outside),
        "min_zmp_margin_m": float(margin[used].min()) if used.any() else None,
        "max_zmp_outside_m": 0.0,
        "max_zmp_outside_time_s": None,
    }
    if outside.any():
        worst = int(np.flatnonzero(outside)[np.argmin(margin[outside])])
        summary["max_zmp_outside_m"] = float(-margin[worst])
        summary["max_zmp_outside_time_s"] = float(np.asarray(frames["time_s"], dtype=float)[worst])
    return summary


__all__ = ["GRAVITY_M_S2", "ZMP_COLUMNS", "ZMP_MODES", "cart_table_zmp", "com_acceleration",
           "dynamic_segments", "run_zmp_columns", "signed_distances", "zmp_columns",
           "zmp_summary"]
