"""Robot descriptions: which joint of a robot plays which part in the mapping, and its soles.

A description is a small TOML file (one per robot; the presets' are in ``imitate_eval/robots/``,
``docs/robots.md`` shows how to write one)::

    name = "talos"
    urdf = "example-robot-data:talos_data/robots/talos_reduced.urdf"   # or a path beside it

    [roles]                     # role = the robot's joint that plays it
    LShoulderPitch = "arm_left_1_joint"
    ...

    [soles]                     # a link in the sole plane, x forward, z up ...
    left = "left_sole_link"
    right = { link = "right_ankle_roll_link", xyz = [0.0, 0.0, -0.035] }   # ... or one below

    [support.sole]              # optional: rectangles in the sole frame (m)
    left = [-0.105, 0.105, -0.065, 0.065]   # x_min, x_max, y_min, y_max

Only the roles and soles are declared: the joints' axes, the zero posture, the links' directions,
the masses and the limits are read from the URDF itself (:mod:`imitate_eval.limbs`).

Roles are named after the NAO joint that plays the same part in its chain (the paper's
Table 1 speaks NAO): ``LShoulderPitch`` and ``LShoulderRoll`` are the two joints that point the
upper arm (in whichever order the chain has them), ``LElbowYaw`` the one that turns it about its
own axis, ``LElbowRoll`` the elbow's bend; ``LHipRoll``, ``LHipPitch`` point the thigh,
``LHipYaw`` turns it about its own axis, ``LKneePitch`` bends the knee, ``LAnklePitch`` and
``LAnkleRoll`` keep the sole level; ``HeadYaw``, ``HeadPitch`` turn the head; ``WaistYaw``,
``WaistRoll``, ``WaistPitch`` turn the upper body on the lower one. :data:`ROLE_INFO` says what
each role does; ``docs/robots.md`` has the table for every preset.
"""

from __future__ import annotations

import functools
import importlib.metadata
import importlib.resources
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import RobotModelError
from .mapping import CANONICAL_JOINTS

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

#: The robot presets, each a description file ``imitate_eval/robots/<name>.toml``.
PRESETS: tuple[str, ...] = ("nao", "romeo", "talos", "icub", "g1")

#: Roles beyond NAO's joints: the thigh's own twist (NAO has none: its HipYawPitch turns about a
#: 45-degree axis and is held) and a waist.
EXTRA_ROLES: tuple[str, ...] = ("LHipYaw", "RHipYaw", "WaistYaw", "WaistRoll", "WaistPitch")
#: Every role, in the order of the mapping's output slots (NAO's 25 first, as the paper's).
ROLES: tuple[str, ...] = CANONICAL_JOINTS + EXTRA_ROLES
ROLE_INDEX: dict[str, int] = {role: i for i, role in enumerate(ROLES)}

_SIDE_ROLE_INFO = {
    "ShoulderPitch": "one of the two joints that point the upper arm",
    "ShoulderRoll": "the other joint that points the upper arm",
    "ElbowYaw": "turns the upper arm about its own axis (its twist, at the shoulder or elbow)",
    "ElbowRoll": "bends the elbow",
    "WristYaw": "turns the forearm about its own axis (held at 0, as the paper fixes the wrist)",
    "Hand": "opens the hand (an opening fraction 0..1, from the Kinect hand state)",
    "HipYawPitch": "NAO's hip joint about a 45-degree axis (held at 0)",
    "HipYaw": "turns the thigh about its own axis (decided by the knee's plane)",
    "HipRoll": "one of the two joints that point the thigh",
    "HipPitch": "the other joint that points the thigh",
    "KneePitch": "bends the knee",
    "AnklePitch": "one of the two joints that keep the sole level",
    "AnkleRoll": "the other joint that keeps the sole level",
}
#: Role -> what it does in the mapping.
ROLE_INFO: dict[str, str] = {
    **{f"{s}{role}": text for s in "LR" for role, text in _SIDE_ROLE_INFO.items()},
    "HeadYaw": "turns the head about the vertical (from face tracking)",
    "HeadPitch": "tilts the head forward (from the Neck->Head vector or face tracking)",
    "WaistYaw": "a waist joint (with the others, the upper torso's rotation on the lower one)",
    "WaistRoll": "a waist joint (with the others, the upper torso's rotation on the lower one)",
    "WaistPitch": "a waist joint (with the others, the upper torso's rotation on the lower one)",
}

#: Roles every description must give (both sides): the limbs the paper's Table 1 is about.
REQUIRED_ROLES: tuple[str, ...] = tuple(
    f"{s}{r}" for s in "LR" for r in ("ShoulderPitch", "ShoulderRoll", "ElbowRoll", "HipRoll",
                                       "HipPitch", "KneePitch"))

#: Where an ``example-robot-data:`` URDF reference is looked up.
_EXAMPLE_ROBOT_DATA = "example-robot-data"

Rectangle = tuple[float, float, float, float]


@dataclass(frozen=True)
class SoleSpec:
    """A sole frame: an existing link, or a new frame ``name`` fixed ``xyz`` (m) below ``link``
    (in the link's axes), x forward and z up."""

    link: str
    xyz: tuple[float, float, float] | None = None
    name: str | None = None

    @property
    def frame(self) -> str:
        return self.link if self.xyz is None else (self.name or f"{self.link}_sole")


@dataclass(frozen=True)
class RobotDescription:
    """What the mapping needs to know about a robot beyond its URDF.

    Attributes:
        name: the robot's name (``summary.json``'s ``robot``).
        urdf: the URDF as written in the file (a path, or ``example-robot-data:<path>``).
        urdf_path: where that URDF is.
        roles: role -> the robot's joint (:data:`ROLES`).
        soles: ``left`` / ``right`` -> :class:`SoleSpec`.
        support: polygon kind (``fsr``, ``sole``) -> side -> rectangle in the sole frame (m);
            the kinds not given are read from the URDF (FSR frames, a sole collision box).
        source: the description file (None: derived from a URDF's Aldebaran joint names).
    """

    name: str
    urdf: str
    urdf_path: Path
    roles: Mapping[str, str]
    soles: Mapping[str, SoleSpec]
    support: Mapping[str, Mapping[str, Rectangle]] = field(default_factory=dict)
    source: Path | None = None

    def joint_roles(self) -> dict[str, str]:
        """Robot joint -> role."""
        return {joint: role for role, joint in self.roles.items()}


def _error(message: str, path: Path | None) -> RobotModelError:
    return RobotModelError(message, path=path)


def preset_error(what: str) -> RobotModelError:
    return RobotModelError(f"{what}; --robot takes a preset ({', '.join(PRESETS)}), a robot "
                           f"description file (.toml, docs/robots.md) or a URDF whose joints "
                           f"use Aldebaran names")


def example_robot_data_file(relative: str, path: Path | None = None) -> Path:
    """The file ``relative`` of the installed example-robot-data package."""
    try:
        dist = importlib.metadata.distribution(_EXAMPLE_ROBOT_DATA)
    except importlib.metadata.PackageNotFoundError:
        raise _error(f"the URDF {relative} comes from the example-robot-data package, which is "
                     f"not installed (pip install example-robot-data)", path) from None
    for entry in dist.files or ():
        if str(entry).replace("\\", "/").endswith(relative):
            return Path(str(dist.locate_file(entry)))
    raise _error(f"example-robot-data {dist.version} has no {relative}", path)


def _resolve_urdf(urdf: str, source: Path | None) -> Path:
    if urdf.startswith(f"{_EXAMPLE_ROBOT_DATA}:"):
        return example_robot_data_file(urdf.split(":", 1)[1], source)
    path = Path(urdf)
    if not path.is_absolute() and source is not None:
        path = source.parent / path
    if not path.is_file():
        raise _error(f"urdf {urdf!r}: no such file ({path})", source)
    return path


def _string(value: Any, where: str, source: Path | None) -> str:
    if not isinstance(value, str) or not value.strip():
        raise _error(f"{where} must be a non-empty string, got {value!r}", source)
    return value.strip()


def _sole(value: Any, side: str, source: Path | None) -> SoleSpec:
    where = f"[soles] {side}"
    if isinstance(value, str):
        return SoleSpec(_string(value, where, source))
    if not isinstance(value, Mapping):
        raise _error(f"{where} must be a link name or {{ link = ..., xyz = [x, y, z] }}, "
                     f"got {value!r}", source)
    unknown = sorted(set(value) - {"link", "xyz", "name"})
    if unknown:
        raise _error(f"{where}: unknown key {unknown[0]!r} (known: link, xyz, name)", source)
    link = _string(value.get("link"), f"{where} link", source)
    xyz = value.get("xyz")
    if xyz is not None:
        if (not isinstance(xyz, list) or len(xyz) != 3
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in xyz)):
            raise _error(f"{where} xyz must be three numbers (m), got {xyz!r}", source)
        xyz = tuple(float(v) for v in xyz)
    name = value.get("name")
    name = None if name is None else _string(name, f"{where} name", source)
    return SoleSpec(link, xyz, name or ("l_sole" if side == "left" else "r_sole"))


def _support(value: Any, source: Path | None) -> dict[str, dict[str, Rectangle]]:
    if not isinstance(value, Mapping):
        raise _error(f"[support] must be a table, got {value!r}", source)
    out: dict[str, dict[str, Rectangle]] = {}
    for kind, sides in value.items():
        if kind not in ("fsr", "sole"):
            raise _error(f"[support] {kind!r}: the polygon kinds are fsr and sole", source)
        if not isinstance(sides, Mapping) or set(sides) - {"left", "right"}:
            raise _error(f"[support.{kind}] takes left and right rectangles", source)
        for side, rect in sides.items():
            if (not isinstance(rect, list) or len(rect) != 4
                    or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                               for v in rect)):
                raise _error(f"[support.{kind}] {side} must be [x_min, x_max, y_min, y_max] "
                             f"(m), got {rect!r}", source)
            x0, x1, y0, y1 = (float(v) for v in rect)
            if not (x0 < 0.0 < x1 and y0 < 0.0 < y1):
                raise _error(f"[support.{kind}] {side} = {rect}: the rectangle must hold the "
                             f"sole frame's origin (x_min < 0 < x_max, y_min < 0 < y_max)",
                             source)
            out.setdefault(kind, {})[side] = (x0, x1, y0, y1)
    return out


def parse_description(data: Mapping[str, Any], source: Path | None,
                      default_name: str = "robot") -> RobotDescription:
    """A :class:`RobotDescription` from the parsed TOML table ``data`` of the file ``source``."""
    unknown = sorted(set(data) - {"name", "urdf", "roles", "soles", "support", "notes"})
    if unknown:
        raise _error(f"unknown key {unknown[0]!r} (known: name, urdf, roles, soles, support, "
                     f"notes)", source)
    name = _string(data.get("name", default_name), "name", source)
    if "urdf" not in data:
        raise _error("no urdf: say which URDF the description is for (urdf = \"robot.urdf\")",
                     source)
    urdf = _string(data["urdf"], "urdf", source)
    urdf_path = _resolve_urdf(urdf, source)
    roles_table = data.get("roles")
    if not isinstance(roles_table, Mapping):
        raise _error("no [roles] table: say which joint plays each role (docs/robots.md)",
                     source)
    roles: dict[str, str] = {}
    for role, joint in roles_table.items():
        if role not in ROLE_INDEX:
            raise _error(f"[roles] {role}: not a role (known: {', '.join(ROLES)})", source)
        roles[role] = _string(joint, f"[roles] {role}", source)
    check_roles(roles, source)
    soles_table = data.get("soles", {"left": "l_sole", "right": "r_sole"})
    if not isinstance(soles_table, Mapping) or set(soles_table) != {"left", "right"}:
        raise _error("[soles] must give left and right", source)
    soles = {side: _sole(soles_table[side], side, source) for side in ("left", "right")}
    support = _support(data.get("support", {}), source)
    return RobotDescription(name=name, urdf=urdf, urdf_path=urdf_path,
                            roles=roles, soles=soles, support=support, source=source)


def check_roles(roles: Mapping[str, str], source: Path | None, *,
                described: bool = True) -> None:
    """A one-line error naming what a role table lacks or repeats (``described``: the roles
    come from a description file, not from a bare URDF's Aldebaran joint names)."""
    missing = [r for r in REQUIRED_ROLES if r not in roles]
    if missing and described:
        raise _error(f"no joint for the roles {', '.join(missing)} (every description needs "
                     f"{', '.join(REQUIRED_ROLES)}; docs/robots.md)", source)
    if missing:
        raise _error(f"the URDF has no joints {', '.join(missing)}: a URDF without a "
                     f"description must name its joints as Aldebaran names NAO's; otherwise "
                     f"write a robot description (docs/robots.md) and pass it to --robot",
                     source)
    seen: dict[str, str] = {}
    for role, joint in roles.items():
        if joint in seen:
            raise _error(f"joint {joint} plays both {seen[joint]} and {role}", source)
        seen[joint] = role
    for pair in (("LAnklePitch", "LAnkleRoll"), ("RAnklePitch", "RAnkleRoll")):
        if (pair[0] in roles) != (pair[1] in roles):
            raise _error(f"{pair[0]} and {pair[1]} go together: give both or neither", source)


def read_description(path: str | Path) -> RobotDescription:
    """The description in the TOML file ``path``."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise _error(f"cannot read the robot description: {exc}", path) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise _error(f"not valid TOML: {exc}", path) from None
    return parse_description(data, path, default_name=path.stem)


def preset_description(name: str) -> RobotDescription:
    """The description of a preset (:data:`PRESETS`)."""
    resource = importlib.resources.files("imitate_eval.robots") / f"{name}.toml"
    with importlib.resources.as_file(resource) as path:
        return read_description(Path(path))


def aldebaran_description(urdf_path: Path, joint_names: set[str]) -> RobotDescription:
    """A description for a URDF whose joints carry Aldebaran's names (NAO's roles by name);
    whether it has every role it needs is checked with the model (:func:`check_roles`)."""
    roles = {role: role for role in ROLES if role in joint_names}
    return RobotDescription(name=urdf_path.stem, urdf=str(urdf_path), urdf_path=urdf_path,
                            roles=roles, soles={"left": SoleSpec("l_sole"),
                                                "right": SoleSpec("r_sole")})


@functools.cache
def _preset_roles(name: str) -> dict[str, str]:
    return dict(preset_description(name).roles)


def truth_robot(truth_joints: set[str], run_name: str, run_roles: Mapping[str, str]
                ) -> tuple[str | None, dict[str, str]]:
    """Which robot a session's ground truth ``true_<joint>`` was posed for, and its roles.

    ``synth --robot NAME`` names the truth after that robot's joints, so the truth belongs to
    the run's own robot when every joint it names plays a role there, else to the first preset
    whose role joints include them all (NAO first: the sessions shipped before ``--robot``).
    Returns ``(name, role -> joint)``, or ``(None, {})`` when no robot has every joint as a role
    (the truth is then compared joint by joint, by name).
    """
    if not truth_joints:
        return None, {}
    if truth_joints <= set(run_roles.values()):
        return run_name, dict(run_roles)
    for name in PRESETS:
        try:
            roles = _preset_roles(name)
        except RobotModelError:     # a preset whose URDF package is not installed
            continue
        if truth_joints <= set(roles.values()):
            return name, roles
    return None, {}


def truth_in_robot_joints(truth_rad: Mapping[str, Any], run_name: str,
                          run_roles: Mapping[str, str]) -> tuple[dict[str, Any], str | None]:
    """A session's ground truth named after the run robot's joints, matched by role.

    Returns ``(joint -> angles, truth robot)``; a truth joint whose role the run's robot has no
    joint for is left out (there is nothing to compare it with), and a truth that belongs to no
    known robot keeps its names.
    """
    owner, roles = truth_robot(set(truth_rad), run_name, run_roles)
    if owner is None or owner == run_name:
        return dict(truth_rad), owner
    role_of = {joint: role for role, joint in roles.items()}
    out = {}
    for joint, values in truth_rad.items():
        target = run_roles.get(role_of[joint])
        if target is not None:
            out[target] = values
    return out, owner
