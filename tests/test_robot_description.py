"""Robot descriptions: the TOML format, its one-line errors, and the ground truth by role."""

from __future__ import annotations

import numpy as np
import pytest

from imitate_eval.errors import RobotModelError
from imitate_eval.robot import load_robot
from imitate_eval.robot_description import (
    PRESETS,
    REQUIRED_ROLES,
    ROLES,
    preset_description,
    read_description,
    truth_in_robot_joints,
    truth_robot,
)

NAO_URDF = preset_description("nao").urdf_path


def write(tmp_path, text: str, name: str = "robot.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def nao_roles_toml(skip: tuple[str, ...] = (), extra: str = "") -> str:
    lines = ['name = "mynao"', f'urdf = "{NAO_URDF}"', "[roles]"]
    lines += [f'{role} = "{joint}"' for role, joint in preset_description("nao").roles.items()
              if role not in skip]
    return "\n".join(lines) + "\n" + extra


def test_every_preset_description_names_only_known_roles_and_the_required_ones():
    for name in PRESETS:
        try:
            description = preset_description(name)
        except RobotModelError as exc:   # example-robot-data missing
            pytest.skip(str(exc))
        assert description.name == name
        assert set(description.roles) <= set(ROLES)
        assert set(REQUIRED_ROLES) <= set(description.roles)
        assert len(set(description.roles.values())) == len(description.roles)


def test_a_description_file_loads_the_robot_it_names(tmp_path):
    robot = load_robot(write(tmp_path, nao_roles_toml()))
    assert robot.name == "mynao"
    assert robot.roles["LShoulderRoll"] == "LShoulderRoll"
    assert robot.support_rectangle("left", "sole") == load_robot("nao").support_rectangle(
        "left", "sole")   # read from the URDF's sole collision box, as NAO's preset gives it


@pytest.mark.parametrize("text, needle", [
    ('urdf = "x.urdf"\n[roles]\n', "no such file"),
    ('name = "r"\n[roles]\nLShoulderPitch = "a"\n', "no urdf"),
    (f'urdf = "{NAO_URDF}"\n', "no [roles]"),
    (f'urdf = "{NAO_URDF}"\n[roles]\nLShoulderTwist = "LShoulderPitch"\n',
     "LShoulderTwist: not a role"),
    (f'urdf = "{NAO_URDF}"\ncolour = "red"\n[roles]\n', "unknown key 'colour'"),
    ("this is = not toml [", "not valid TOML"),
])
def test_malformed_descriptions_are_one_line_errors(tmp_path, text, needle):
    path = write(tmp_path, text)
    with pytest.raises(RobotModelError) as info:
        read_description(path)
    message = str(info.value)
    assert "\n" not in message and needle in message and "robot.toml" in message


def test_missing_roles_are_named(tmp_path):
    path = write(tmp_path, nao_roles_toml(skip=("LKneePitch", "RElbowRoll")))
    with pytest.raises(RobotModelError) as info:
        load_robot(path)
    message = str(info.value)
    assert "\n" not in message and "LKneePitch" in message and "RElbowRoll" in message


def test_a_joint_that_is_not_in_the_urdf_or_plays_two_roles(tmp_path):
    text = nao_roles_toml().replace('HeadYaw = "HeadYaw"', 'HeadYaw = "NeckYaw"')
    with pytest.raises(RobotModelError, match="HeadYaw = 'NeckYaw': not a joint of the URDF"):
        load_robot(write(tmp_path, text))
    text = nao_roles_toml().replace('HeadYaw = "HeadYaw"', 'HeadYaw = "HeadPitch"')
    with pytest.raises(RobotModelError, match="HeadPitch plays both"):
        load_robot(write(tmp_path, text))
    text = nao_roles_toml().replace('RHipRoll = "RHipRoll"',
                                    'RHipRoll = "RHipRoll"\nRHipYaw = "RHipYawPitch"')
    with pytest.raises(RobotModelError, match="mimic joint"):
        load_robot(write(tmp_path, text))


def test_a_bare_urdf_without_aldebaran_names_says_to_write_a_description(tmp_path):
    text = NAO_URDF.read_text().replace('name="LShoulderRoll"', 'name="l_shoulder_roll"')
    path = tmp_path / "other.urdf"
    path.write_text(text)
    with pytest.raises(RobotModelError) as info:
        load_robot(path)
    message = str(info.value)
    assert "\n" not in message and "LShoulderRoll" in message and "description" in message


def test_soles_and_support_are_checked(tmp_path):
    bad_rect = nao_roles_toml(extra="[support.sole]\nleft = [0.01, 0.1, -0.03, 0.03]\n")
    with pytest.raises(RobotModelError, match="must hold the sole frame's origin"):
        read_description(write(tmp_path, bad_rect))
    no_link = nao_roles_toml(extra='[soles]\nleft = { link = "l_toe", xyz = [0, 0, -0.01] }\n'
                                   'right = "r_sole"\n')
    with pytest.raises(RobotModelError, match="no link 'l_toe'"):
        load_robot(write(tmp_path, no_link))
    taken = no_link.replace('"l_toe"', '"l_ankle"')   # the new frame's default name is l_sole
    with pytest.raises(RobotModelError, match="already has a link 'l_sole'"):
        load_robot(write(tmp_path, taken))


def test_a_sole_placed_below_a_link_becomes_a_frame_there(tmp_path):
    # NAO's l_sole sits 0.04519 m below its l_ankle link: put a new sole frame there instead.
    text = nao_roles_toml(extra='[soles]\nleft = { link = "l_ankle", xyz = [0, 0, -0.04519], '
                                'name = "my_left_sole" }\nright = "r_sole"\n')
    robot = load_robot(write(tmp_path, text))
    nao = load_robot("nao")
    assert robot.sole_frames["left"] == "my_left_sole"
    for r in (robot, nao):
        r.update(r.configuration(r.initial_joint_angles()))
    np.testing.assert_allclose(robot.frame_pose("my_left_sole")[1], nao.frame_pose("l_sole")[1],
                               atol=1e-12)
    # The FSR frames are fixed to the same ankle: their bounding box in the new sole frame
    # (the URDF's LFsrFL/FR/RL/RR origins; the preset gives NAO the rectangle inside them).
    assert robot.support_rectangle("left", "fsr") == pytest.approx(
        (-0.03025, 0.07025, -0.0231, 0.0299), abs=1e-12)


# ------------------------------------------------------------------- ground truth by role

def test_the_truths_robot_is_found_from_its_joint_names():
    nao_roles = preset_description("nao").roles
    romeo_roles = preset_description("romeo").roles
    nao_truth = {"LShoulderRoll", "LElbowRoll", "HeadYaw"}
    assert truth_robot(nao_truth, "nao", nao_roles)[0] == "nao"
    assert truth_robot(nao_truth, "romeo", romeo_roles)[0] == "nao"
    romeo_truth = {"LShoulderYaw", "LElbowYaw", "NeckYaw", "TrunkYaw"}
    assert truth_robot(romeo_truth, "romeo", romeo_roles)[0] == "romeo"
    assert truth_robot(romeo_truth, "nao", nao_roles)[0] == "romeo"
    assert truth_robot({"some_joint"}, "nao", nao_roles) == (None, {})


def test_a_nao_truth_is_renamed_after_romeos_joints_by_role():
    romeo_roles = preset_description("romeo").roles
    truth = {"LShoulderRoll": np.array([0.1]), "LElbowYaw": np.array([0.2]),
             "LElbowRoll": np.array([-0.3]), "HeadYaw": np.array([0.4]),
             "LHipYawPitch": np.array([0.0])}
    converted, owner = truth_in_robot_joints(truth, "romeo", romeo_roles)
    assert owner == "nao"
    # Romeo's ShoulderYaw plays ShoulderRoll, its ElbowRoll the twist (NAO's ElbowYaw), its
    # ElbowYaw the bend (NAO's ElbowRoll); it has no HipYawPitch.
    assert converted == {"LShoulderYaw": truth["LShoulderRoll"],
                         "LElbowRoll": truth["LElbowYaw"], "LElbowYaw": truth["LElbowRoll"],
                         "NeckYaw": truth["HeadYaw"]}
    same, owner = truth_in_robot_joints(truth, "nao", preset_description("nao").roles)
    assert owner == "nao" and same == truth
