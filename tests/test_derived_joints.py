"""Derived joints of skeleton layouts: SpineShoulder estimated where a tracker lacks it.

The formula is restated here from docs/session-format.md, "SpineShoulder where a recording
lacks it": SpineShoulder = 0.59 Neck + 0.57 SpineMid - 0.16 SpineBase, state 1 (inferred). The
expected errors on ideal skeletons are hand calculations from the synthetic body's segment lengths
(synth.BodyShape "average": SpineBase->SpineMid a = 0.26 m, SpineMid->SpineShoulder b = 0.22 m,
SpineShoulder->Neck c = 0.08 m), not the code's output.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from imitate_eval.layouts import (
    AZURE_KINECT,
    KINECT_V2,
    KINECT_V2_FIRST_20,
    DerivedJoint,
    SkeletonLayout,
    to_kinect_v2,
)
from imitate_eval.skeleton import JOINT_INDEX, KINECT_JOINTS
from imitate_eval.synth import pose_points

SS, NECK, MID, BASE = (JOINT_INDEX[n] for n in ("SpineShoulder", "Neck", "SpineMid", "SpineBase"))
A, B, C = 0.26, 0.22, 0.08  # the "average" body's spine segments, metres


def first_20(points_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Kinect v2 skeletons as ExerciseCheck keeps them (joints 20..24 removed), converted."""
    return to_kinect_v2(KINECT_V2_FIRST_20, points_m[:, :20])


def unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_which_layouts_derive_spine_shoulder():
    assert [d.joint for d in KINECT_V2_FIRST_20.derived] == ["SpineShoulder"]
    assert dict(KINECT_V2_FIRST_20.derived[0].weights) == {"Neck": 0.59, "SpineMid": 0.57,
                                                           "SpineBase": -0.16}
    assert KINECT_V2.derived == () and AZURE_KINECT.derived == ()  # both have a SpineShoulder


def test_a_straight_spine_puts_the_estimate_1_4_mm_below():
    """Spine points on one line, SpineBase at 0, SpineMid at a, SpineShoulder at a + b, Neck at
    a + b + c: the estimate sits at 0.59 (a + b + c) + 0.57 a, (0.16 a - 0.41 b + 0.59 c) =
    0.0416 - 0.0902 + 0.0472 = -0.0014 m from SpineShoulder along the spine."""
    points = pose_points({}, "average")  # no twist: upper and lower torso share their axes
    spine = unit(points[:, SS] - points[:, BASE])
    np.testing.assert_allclose(unit(points[:, NECK] - points[:, BASE]), spine, atol=1e-12)
    estimate, state = first_20(points)
    np.testing.assert_allclose(estimate[:, SS] - points[:, SS], -0.0014 * spine, rtol=0,
                               atol=1e-12)
    assert (state[:, SS] == 1).all()


@pytest.mark.parametrize("twist", [(0.0, 0.3, 0.0), (0.0, 0.0, -0.25), (0.4, 0.2, 0.1)])
def test_a_bent_spine_moves_the_estimate_as_the_formula_says(twist):
    """The upper torso turned on the lower one at SpineMid: with w the lower spine's direction
    and v the upper one's (the neck continues it), SpineMid = SB + a w, SpineShoulder = SpineMid
    + b v, Neck = SpineShoulder + c v, so estimate - SpineShoulder = (0.59 c - 0.41 b) v
    + 0.16 a w. For a forward lean of 0.3 rad that is 1.27 cm."""
    points = pose_points({}, "average", torso_twist_rad=twist)
    w = unit(points[:, MID] - points[:, BASE])
    v = unit(points[:, SS] - points[:, MID])
    estimate, _ = first_20(points)
    expected = (0.59 * C - 0.41 * B) * v + 0.16 * A * w
    np.testing.assert_allclose(estimate[:, SS] - points[:, SS], expected, rtol=0, atol=1e-12)
    if twist == (0.0, 0.3, 0.0):
        size = math.sqrt(0.0430**2 + 0.0416**2 - 2 * 0.0430 * 0.0416 * math.cos(0.3))
        assert np.linalg.norm(estimate[0, SS] - points[0, SS]) == pytest.approx(size, abs=1e-9)
        assert size == pytest.approx(0.0127, abs=1e-4)


def test_inputs_decide_the_state_of_the_estimate():
    """Inferred when the inputs are tracked or inferred; missing (NaN, 0) in a frame where one
    input is missing or untracked; the dropped hand tips and thumbs stay missing."""
    points = pose_points({}, "average", torso_twist_rad=np.zeros((3, 3)))
    layout = SkeletonLayout(name="with states", joints=KINECT_JOINTS[:20],
                            kinect_source={n: n for n in KINECT_JOINTS[:20]},
                            state_of_confidence=(0, 1, 2))
    confidence = np.full((3, 20), 2)
    confidence[1, NECK] = 1     # an inferred input: the estimate is still inferred
    confidence[2, BASE] = 0     # an untracked input (with numbers): no estimate
    got, state = to_kinect_v2(layout, points[:, :20], confidence)
    np.testing.assert_array_equal(state[:, SS], [1, 1, 0])
    assert np.isfinite(got[:2, SS]).all() and np.isnan(got[2, SS]).all()
    source = points[:, :20].copy()
    source[0, MID, 1] = np.nan  # a missing input
    got, state = first_20(np.concatenate([source, points[:, 20:]], axis=1))
    assert state[0, SS] == 0 and np.isnan(got[0, SS]).all() and state[1, SS] == 1
    tips = [JOINT_INDEX[n] for n in ("HandTipLeft", "ThumbLeft", "HandTipRight", "ThumbRight")]
    assert np.isnan(got[:, tips]).all() and (state[:, tips] == 0).all()


def test_a_third_layout_without_spine_shoulder_reuses_the_estimate():
    """A made-up tracker in centimetres, y down and x right, with no chest joint: the layout
    table names nothing extra and gets SpineShoulder, in Kinect space and metres."""
    names = ("SpineBase", "SpineMid", "Neck", "Head", "ShoulderLeft", "ShoulderRight")
    joints = ("pelvis", "belly", "neck", "head", "l_shoulder", "r_shoulder")
    layout = SkeletonLayout(name="no chest", joints=joints,
                            kinect_source=dict(zip(names, joints, strict=True)),
                            axes_to_kinect=((-1, 0, 0), (0, -1, 0), (0, 0, 1)),
                            metres_per_unit=0.01)
    assert [d.joint for d in layout.derived] == ["SpineShoulder"]
    kinect = pose_points({}, "average", torso_twist_rad=(0.1, 0.2, 0.0))
    source = np.stack([kinect[:, JOINT_INDEX[n]] for n in names], axis=1) * [-100, -100, 100]
    got, state = to_kinect_v2(layout, source)
    expected = 0.59 * kinect[:, NECK] + 0.57 * kinect[:, MID] - 0.16 * kinect[:, BASE]
    np.testing.assert_allclose(got[:, SS], expected, rtol=0, atol=1e-12)
    assert (state[:, SS] == 1).all()
    # without SpineBase there is nothing to derive it from: SpineShoulder stays missing
    partial = SkeletonLayout(name="no pelvis", joints=joints[1:],
                             kinect_source=dict(zip(names[1:], joints[1:], strict=True)))
    assert partial.derived == ()
    # a layout may opt out
    none = SkeletonLayout(name="opted out", joints=joints,
                          kinect_source=dict(zip(names, joints, strict=True)), derived=())
    assert (to_kinect_v2(none, source)[1][:, SS] == 0).all()


def test_derived_joints_that_are_not_estimates_are_refused():
    with pytest.raises(ValueError, match="do not sum to 1"):
        DerivedJoint(joint="SpineShoulder", weights={"Neck": 0.5, "SpineMid": 0.4})
    with pytest.raises(ValueError, match="unknown joints"):
        DerivedJoint(joint="Chest", weights={"Neck": 1.0})
    with pytest.raises(ValueError, match="among its own inputs"):
        DerivedJoint(joint="Neck", weights={"Neck": 0.5, "Head": 0.5})
    spine_shoulder = KINECT_V2_FIRST_20.derived[0]
    with pytest.raises(ValueError, match="has a source of its own"):
        SkeletonLayout(name="both", joints=KINECT_JOINTS,
                       kinect_source=dict(KINECT_V2.kinect_source), derived=(spine_shoulder,))
    with pytest.raises(ValueError, match="needs a joint the layout has no source for"):
        SkeletonLayout(name="no base", joints=("n", "m"),
                       kinect_source={"Neck": "n", "SpineMid": "m"}, derived=(spine_shoulder,))
