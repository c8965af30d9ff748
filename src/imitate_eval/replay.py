"""The simulated robot of a run, rebuilt from ``frames.parquet``: poses, feet, support polygons.

``frames.parquet`` holds every driven joint angle (``robot_J``) and, since the ZMP columns were
added, the floating base of each frame's configuration in the world frame of ``com_*_m``
(:data:`BASE_POSE_COLUMNS`: position and Pinocchio's x, y, z, w quaternion). From these this
module rebuilds each frame's configuration and runs Pinocchio's forward kinematics on it, so that
``imitate-eval report RUN_DIR`` can redraw the animation and the support-polygon figure from the
run's files alone. A robot joint without a ``robot_J`` column (a robot with joints the mapping
does not drive) is put at its initial angle, as the simulation holds it.

The support polygon of a frame is built as the balancer builds it (``balance.support_polygon``):
from the soles named by the frame's ``support`` column, each taken level on the ground with its
own yaw and x-y position (the simulation keeps soles in contact at exactly such poses, to 1e-7 m).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd
import pinocchio as pin

from .errors import RunDirectoryError

#: frames.parquet columns of the floating base: world position (m) and unit quaternion.
BASE_POSE_COLUMNS = ("base_world_x_m", "base_world_y_m", "base_world_z_m",
                     "base_quat_x", "base_quat_y", "base_quat_z", "base_quat_w")

#: The soles of each value of the ``support`` column.
SUPPORT_SIDES = {"both": ("left", "right"), "left": ("left",), "right": ("right",)}


def base_pose_columns(q_batch: np.ndarray) -> dict[str, np.ndarray]:
    """The :data:`BASE_POSE_COLUMNS` of ``(n, nq)`` configurations (their first 7 coordinates)."""
    q_batch = np.asarray(q_batch, dtype=float)
    return {name: q_batch[:, k] for k, name in enumerate(BASE_POSE_COLUMNS)}


def has_base_pose(frames: pd.DataFrame) -> bool:
    return all(c in frames.columns for c in BASE_POSE_COLUMNS)


def configurations(frames: pd.DataFrame, robot) -> np.ndarray:
    """``(n, nq)`` robot configurations of a frames table.

    Raises:
        RunDirectoryError: a base pose column is missing (a run written before they existed:
            rerun ``imitate-eval map``) or a value is not finite.
    """
    missing = [c for c in BASE_POSE_COLUMNS if c not in frames.columns]
    if missing:
        raise RunDirectoryError(f"frames.parquet has no column {missing[0]!r} (the robot's base "
                                "pose); rerun 'imitate-eval map' to write it")
    q = np.empty((len(frames), robot.nq))
    q[:, :7] = frames[list(BASE_POSE_COLUMNS)].to_numpy(dtype=float)
    initial = robot.initial_joint_angles()
    for k, name in enumerate(robot.joint_names):
        column = f"robot_{name}"
        q[:, 7 + k] = frames[column].to_numpy(dtype=float) if column in frames else initial[k]
    bad = np.flatnonzero(~np.isfinite(q).all(axis=1))
    if bad.size:
        raise RunDirectoryError(f"frames.parquet row {int(bad[0])}: the robot's configuration "
                                "has a missing or non-finite value")
    return q


@dataclass(frozen=True)
class RobotReplay:
    """Forward kinematics of every frame of a run (world frame of ``com_*_m``, m).

    Attributes:
        keypoints_m: ``(n, k, 3)`` the robot's keypoints (``robot.keypoint_names``: shoulders,
            elbows, wrists, hips, knees, ankles, neck, head, soles).
        keypoint_names: their names.
        sole_corners_m: ``(n, 2, 4, 2)`` x-y corners of the left and right support rectangles
            (the polygon kind of the run), each sole level at its own yaw.
        sole_height_m: ``(n, 2)`` height of the left and right sole origins above the ground.
        polygons: each frame's support polygon (:class:`~imitate_eval.balance.SupportPolygon`)
            from the soles of its ``support`` value.
    """

    keypoints_m: np.ndarray
    keypoint_names: tuple[str, ...]
    sole_corners_m: np.ndarray
    sole_height_m: np.ndarray
    polygons: tuple

    def keypoint(self, name: str) -> np.ndarray:
        """``(n, 3)`` one keypoint over the frames."""
        return self.keypoints_m[:, self.keypoint_names.index(name)]


def _sole_poses(robot, q_batch: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(n, 2)`` yaw (rad) and ``(n, 2, 3)`` origins of the left and right sole frames."""
    model = robot.model
    data = model.createData()
    ids = [model.getFrameId(robot.sole_frames[side]) for side in ("left", "right")]
    yaw = np.empty((len(q_batch), 2))
    origins = np.empty((len(q_batch), 2, 3))
    for n, q in enumerate(q_batch):
        pin.forwardKinematics(model, data, robot.full_configuration(q))
        for k, fid in enumerate(ids):
            placement = pin.updateFramePlacement(model, data, fid)
            rotation = placement.rotation
            yaw[n, k] = np.arctan2(rotation[1, 0], rotation[0, 0])
            origins[n, k] = placement.translation
    return yaw, origins


def sole_rectangles(robot, kind: str, yaw_rad: np.ndarray, origins_m: np.ndarray) -> np.ndarray:
    """``(n, 2, 4, 2)`` world x-y corners of the support rectangles of level soles.

    Args:
        robot: the robot (its ``support_rectangle`` per side and polygon kind).
        kind: ``"fsr"`` or ``"sole"`` (the balancer's ``support_polygon`` setting).
        yaw_rad: ``(n, 2)`` sole yaws; origins_m: ``(n, 2, 3)`` sole origins (x-y used).
    """
    out = np.empty(yaw_rad.shape + (4, 2))
    for k, side in enumerate(("left", "right")):
        x_min, x_max, y_min, y_max = robot.support_rectangle(side, polygon=kind)
        local = np.array([[x_min, y_min], [x_max, y_min], [x_max, y_max], [x_min, y_max]])
        c, s = np.cos(yaw_rad[:, k])[:, None], np.sin(yaw_rad[:, k])[:, None]
        x, y = local[:, 0], local[:, 1]
        out[:, k, :, 0] = origins_m[:, k, None, 0] + c * x - s * y
        out[:, k, :, 1] = origins_m[:, k, None, 1] + s * x + c * y
    return out


def _cross(o: tuple, a: tuple, b: tuple) -> float:
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


def convex_polygon(points_xy_m: np.ndarray):
    """:meth:`SupportPolygon.from_points <imitate_eval.balance.SupportPolygon.from_points>`
    (the same monotone chain on the same rounded, sorted points) on Python floats: a run of ten
    minutes has 18,000 frames, and on 4-8 points numpy's per-call cost is most of the work."""
    from .balance import SupportPolygon

    pts = sorted({(round(x, 12), round(y, 12)) for x, y in np.asarray(points_xy_m).tolist()})
    if len(pts) < 3:
        raise ValueError(f"a support polygon needs 3 distinct points, got {len(pts)}")
    lower: list[tuple] = []
    for p in pts:
        while len(lower) >= 2 and _cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    upper: list[tuple] = []
    for p in reversed(pts):
        while len(upper) >= 2 and _cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    vertices = lower[:-1] + upper[:-1]
    if len(vertices) < 3:
        raise ValueError("the support points are collinear")
    normals, offsets = [], []
    for (ax, ay), (bx, by) in zip(vertices, vertices[1:] + vertices[:1], strict=True):
        # Outward normal of a counter-clockwise edge (ex, ey) is (ey, -ex).
        length = math.hypot(bx - ax, by - ay)
        nx, ny = (by - ay) / length, -(bx - ax) / length
        normals.append((nx, ny))
        offsets.append(nx * ax + ny * ay)
    return SupportPolygon(np.array(vertices), np.array(normals), np.array(offsets))


def support_polygons(sole_corners_m: np.ndarray, support) -> tuple:
    """Each frame's support polygon: the convex hull of the rectangles of its soles in contact
    (``support``: ``both``, ``left`` or ``right`` per frame; another value gives None)."""
    polygons = []
    cache: dict[tuple, object] = {}
    for corners, value in zip(sole_corners_m, support, strict=True):
        sides = SUPPORT_SIDES.get(str(value))
        if sides is None:
            polygons.append(None)
            continue
        points = np.vstack([corners[0 if side == "left" else 1] for side in sides])
        key = (sides, points.tobytes())
        if key not in cache:   # frames standing still on the very same soles
            cache[key] = convex_polygon(points)
        polygons.append(cache[key])
    return tuple(polygons)


def replay(frames: pd.DataFrame, robot, kind: str = "fsr",
           q_batch: np.ndarray | None = None, keypoints: bool = True) -> RobotReplay:
    """Forward kinematics, feet and support polygons of every frame of a run.

    Args:
        frames: a frames.parquet table (``robot_J``, :data:`BASE_POSE_COLUMNS`, ``support``).
        robot: the run's :class:`~imitate_eval.robot.Robot`.
        kind: the support polygon kind of the run (``settings.balance.support_polygon``).
        q_batch: the configurations, when already at hand (default: from ``frames``).
        keypoints: False leaves ``keypoints_m`` empty ``(n, 0, 3)`` (the polygons alone cost
            half as much).
    """
    q = configurations(frames, robot) if q_batch is None else np.asarray(q_batch, dtype=float)
    yaw, origins = _sole_poses(robot, q)
    corners = sole_rectangles(robot, kind, yaw, origins)
    return RobotReplay(keypoints_m=robot.keypoints_batch(q) if keypoints
                       else np.empty((len(q), 0, 3)),
                       keypoint_names=tuple(robot.keypoint_names),
                       sole_corners_m=corners, sole_height_m=origins[:, :, 2],
                       polygons=support_polygons(corners, np.asarray(frames["support"])))


__all__ = ["BASE_POSE_COLUMNS", "RobotReplay", "base_pose_columns", "configurations",
           "convex_polygon", "has_base_pose", "replay", "sole_rectangles", "support_polygons"]
