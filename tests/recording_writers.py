"""Writers of the importers' formats, from their documentation, for the tests: a Kinect v2
skeleton written as node-kinect2 body frames, ExerciseCheck records, Azure Kinect
``offline_processor`` JSON and an Azure Kinect CSV export.

The Azure writers restate the joint correspondence and the axes from the documentation
(``docs/session-format.md``), not from ``imitate_eval.layouts``, so that a round trip through
them checks the importer's table against an independent statement of it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

#: Azure Kinect joints in ``k4abt_joint_id_t`` order (Azure Kinect Body Tracking SDK,
#: ``k4abttypes.h``; Microsoft's "Azure Kinect body tracking joints" page).
AZURE_JOINTS = (
    "PELVIS", "SPINE_NAVEL", "SPINE_CHEST", "NECK", "CLAVICLE_LEFT", "SHOULDER_LEFT",
    "ELBOW_LEFT", "WRIST_LEFT", "HAND_LEFT", "HANDTIP_LEFT", "THUMB_LEFT", "CLAVICLE_RIGHT",
    "SHOULDER_RIGHT", "ELBOW_RIGHT", "WRIST_RIGHT", "HAND_RIGHT", "HANDTIP_RIGHT", "THUMB_RIGHT",
    "HIP_LEFT", "KNEE_LEFT", "ANKLE_LEFT", "FOOT_LEFT", "HIP_RIGHT", "KNEE_RIGHT", "ANKLE_RIGHT",
    "FOOT_RIGHT", "HEAD", "NOSE", "EYE_LEFT", "EAR_LEFT", "EYE_RIGHT", "EAR_RIGHT")

#: The Azure joint (index into AZURE_JOINTS) standing for each Kinect v2 joint, in Kinect SDK
#: 2.0 JointType order: SpineBase <- PELVIS, SpineMid <- SPINE_NAVEL, Neck <- NECK, Head <-
#: HEAD, the limbs by name, SpineShoulder <- SPINE_CHEST, hand tips and thumbs by name.
AZURE_OF_KINECT = (0, 1, 3, 26, 5, 6, 7, 8, 12, 13, 14, 15, 18, 19, 20, 21, 22, 23, 24, 25,
                   2, 9, 10, 16, 17)
#: Azure joints without a Kinect v2 counterpart: clavicles, nose, eyes, ears.
AZURE_ONLY = (4, 11, 27, 28, 29, 30, 31)


def kinect_to_azure_mm(points_m: np.ndarray, dtype=np.float64) -> np.ndarray:
    """``(n, 25, 3)`` Kinect v2 camera-space metres as ``(n, 32, 3)`` Azure millimetres.

    Azure axes: x right, y down, z forward as the camera sees; Kinect v2: x to the sensor's
    left, y up, z forward, so x and y change sign. The Azure-only joints are placed where a
    body has them, near their neighbours (clavicles between the spine chest and the shoulders,
    the face a little in front of the head), so that they are plausible and never used.
    """
    n = points_m.shape[0]
    azure = np.full((n, 32, 3), np.nan)
    azure[:, list(AZURE_OF_KINECT)] = points_m
    chest, head = azure[:, 2], azure[:, 26]
    azure[:, 4] = 0.5 * (chest + azure[:, 5])
    azure[:, 11] = 0.5 * (chest + azure[:, 12])
    forward = np.array([0.0, 0.0, -0.08])  # towards the sensor, in Kinect axes
    azure[:, 27] = head + forward
    for k, side in ((28, 0.03), (30, -0.03)):
        azure[:, k] = head + forward + [side, 0.03, 0.0]
    for k, side in ((29, 0.07), (31, -0.07)):
        azure[:, k] = head + [side, 0.0, 0.0]
    mm = azure * np.array([-1000.0, -1000.0, 1000.0])
    return mm.astype(dtype).astype(np.float64)


def _number(value: float) -> float | None:
    return None if not np.isfinite(value) else float(value)


def node_kinect2_frames(session, slot: int = 2, tracking_id: str = "72057594037927999",
                        timestamps_ms: np.ndarray | None = None) -> list[dict]:
    """The session as node-kinect2 body frames: 6 body slots per frame, the demonstrator in
    ``slot``; a frame where every point is missing has no tracked body."""
    frames = []
    for i in range(session.n_frames):
        bodies = [{"bodyIndex": k, "tracked": False} for k in range(6)]
        points = session.points_m[i]
        if np.isfinite(points).any():
            joints = [{"depthX": 0.5, "depthY": 0.5, "colorX": 0.5, "colorY": 0.5,
                       "cameraX": _number(p[0]), "cameraY": _number(p[1]),
                       "cameraZ": _number(p[2]), "orientationX": 0.0, "orientationY": 0.0,
                       "orientationZ": 0.0, "orientationW": 1.0} for p in points]
            bodies[slot] = {"bodyIndex": slot, "tracked": True, "trackingId": tracking_id,
                            "leftHandState": int(session.hand_state[i, 0]),
                            "rightHandState": int(session.hand_state[i, 1]), "joints": joints}
        frame = {"bodies": bodies}
        if timestamps_ms is not None:
            frame["timestamp"] = float(timestamps_ms[i])
        frames.append(frame)
    return frames


def azure_offline_json(points_mm: np.ndarray, body_id: int = 1, frame_ids=None,
                       timestamps_usec=None) -> dict:
    """``(n, 32, 3)`` Azure millimetres as the ``offline_processor`` sample writes them."""
    n = points_mm.shape[0]
    frame_ids = range(n) if frame_ids is None else frame_ids
    timestamps_usec = [33_333 * i for i in range(n)] if timestamps_usec is None \
        else timestamps_usec
    frames = []
    for i, (frame_id, stamp) in enumerate(zip(frame_ids, timestamps_usec, strict=True)):
        body = {"body_id": body_id,
                "joint_positions": [[_number(v) for v in p] for p in points_mm[i]],
                "joint_orientations": [[1.0, 0.0, 0.0, 0.0]] * 32}
        frames.append({"timestamp_usec": int(stamp), "frame_id": int(frame_id),
                       "num_bodies": 1, "bodies": [body]})
    return {"k4abt_sdk_version": "1.1.2", "source_file": "take.mkv",
            "joint_names": list(AZURE_JOINTS), "frames": frames}


def write_json(value, path: Path) -> Path:
    path.write_text(json.dumps(value))
    return path
