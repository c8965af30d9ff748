"""Every threshold, period and gain of the pipeline, in one TOML-loadable configuration.

The paper gives h0 = 5 cm, three consecutive motion loops, and a QP solved every 20 ms; it leaves
h0', d0, d0', omega0, the safety margin d_s, the locomotion-loop length and the gaits open. The
defaults chosen for those are documented field by field below and in ``docs/configuration.md``.
``imitate-eval map --config FILE.toml`` overrides any subset; an unknown section or key, a value
of the wrong type or out of range is a :class:`~imitate_eval.errors.ConfigError`.
"""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import ConfigError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib


def _spec(default: Any, low: float | None = None, high: float | None = None,
          choices: tuple[str, ...] | None = None, doc: str = "") -> Any:
    return field(default=default, metadata={"low": low, "high": high, "choices": choices,
                                            "doc": doc})


@dataclass(frozen=True)
class MappingConfig:
    temporal_filter: str = _spec("torso-template",
                                 choices=("torso-template", "continuity", "none"),
                                 doc="'torso-template': the torso frames come from the two "
                                     "rigid torso bodies fitted to their averaged shapes, with "
                                     "the continuity rules; 'continuity': ill-conditioned angles "
                                     "blend towards their measurement and targets jump at most "
                                     "max_jump_rad unless a deciding link turned fast; 'none': "
                                     "the plain per-frame formulas (an angle is held only where "
                                     "its geometry is degenerate)")
    torso_template_tau_s: float = _spec(3.0, 0.01, 600.0,
                                        doc="the torso template's shape is averaged over about "
                                            "this long")
    torso_outlier_m: float = _spec(0.06, 0.001, 10.0,
                                   doc="a torso point this far off the template's fit is left "
                                       "out of it for that frame (a leaping error)")
    torso_bend_shrinkage: bool = _spec(True,
                                       doc="with the torso template: each torso body's bend "
                                           "relative to the whole torso is shrunk towards its "
                                           "running mean as far as the fits' residual noise "
                                           "explains its variation (false: each body's own "
                                           "fit)")
    limb_fit: bool = _spec(True,
                           doc="with the torso template: each arm and leg (shoulder, elbow, "
                               "wrist; hip, knee, ankle) is fitted, by least squares, to its "
                               "bones' running lengths, a bone whose length leaps more than "
                               "limb_outlier_m leaves its point out for that frame (false: the "
                               "measured limb points)")
    limb_length_tau_s: float = _spec(10.0, 0.01, 1e6,
                                     doc="the limb fit's bone lengths are averaged over about "
                                         "this long")
    limb_outlier_m: float = _spec(0.1, 0.001, 10.0,
                                  doc="a limb point whose bone length is this far off both its "
                                      "running mean and its last plausible value is a leaping "
                                      "error")
    arm_shrinkage: bool = _spec(True,
                                doc="with the limb fit: each arm bone's direction in its "
                                    "upper-torso frame is shrunk towards its running mean as "
                                    "far as the point noise its length residuals measure "
                                    "explains its variation (false: the fitted directions)")
    arm_shrinkage_tau_s: float = _spec(1.0, 0.01, 600.0,
                                       doc="the arm shrinkage's running mean and variance of "
                                           "each bone's direction span about this long")
    arm_shrinkage_max_sd: float = _spec(1.0, 0.0, 100.0,
                                        doc="the arm shrinkage moves a direction component at "
                                            "most this many of its noise standard deviations "
                                            "towards its running mean")
    inferred_policy: str = _spec("use", choices=("use", "hold"),
                                 doc="inferred joints: 'use' them (flagged) or 'hold' the last "
                                     "value as for untracked joints")
    degenerate_sin: float = _spec(1e-3, 0.0, 0.5,
                                  doc="a cross product whose norm is below this fraction of the "
                                      "product of the link lengths is degenerate: the angle it "
                                      "decides keeps its last well-defined value")
    well_conditioned_sin: float = _spec(0.2, 0.0, 1.0,
                                        doc="an angle whose deciding vector is at least this far "
                                            "(a sine) from its singular direction is read as "
                                            "measured; nearer, it moves only part of the way "
                                            "from its previous value (0: no blending, the "
                                            "paper's per-frame formulas)")
    ill_conditioned_sin: float = _spec(0.05, 0.0, 1.0,
                                       doc="at or below this sine from the singular direction "
                                           "the angle keeps its previous value (between the "
                                           "two, a smooth blend)")
    max_jump_rad: float = _spec(1.0, 0.0, 100.0,
                                doc="no target moves more than this between consecutive frames "
                                    "unless a link vector deciding it turned by more than "
                                    "jump_turn_rad (100: no limit)")
    jump_turn_rad: float = _spec(0.5, 0.0, 3.15,
                                 doc="a turn of a deciding link vector larger than this in one "
                                     "frame allows a target jump beyond max_jump_rad")
    max_hyperextension_rad: float = _spec(0.2, 0.0, 3.15,
                                          doc="a knee whose 3-D bend exceeds this is flexed "
                                              "forwards, whatever its projection says (Kinect "
                                              "cannot show a knee bent backwards further)")


@dataclass(frozen=True)
class LoopConfig:
    motion_loop_frames: int = _spec(1, 1, 1000,
                                    doc="Kinect frames per motion loop; a loop decides on its "
                                        "first frame (paper 3.1). 1: every frame is a loop; 8 "
                                        "at 30 fps gives the paper's mean loop of 0.26 s")
    locomotion_loop_motion_loops: int = _spec(30, 1, 10000,
                                              doc="motion loops per locomotion loop (paper 3.1, "
                                                  "length not given; 30 frames = 1 s)")


@dataclass(frozen=True)
class ModeConfig:
    h0_m: float = _spec(0.05, 0.0, 1.0, doc="foot-lift height threshold h0 (paper: 5 cm)")
    h0_prime_m: float = _spec(0.02, 0.0, 1.0,
                              doc="h0': leg imitation in double support only above this height "
                                  "difference")
    consecutive_loops: int = _spec(3, 1, 100,
                                   doc="motion loops in a row a condition must hold to switch "
                                       "(paper: 3)")
    d0_m: float = _spec(0.15, 0.0, 10.0,
                        doc="d0: both feet displaced this far in one locomotion loop start a walk")
    d0_prime_m: float = _spec(0.04, 0.0, 10.0,
                              doc="d0': no leg imitation in a loop where either foot moved more")
    omega0_rad: float = _spec(0.3, 0.0, 3.15, doc="omega0: body turn that starts a walk")
    h0_release_m: float = _spec(0.03, 0.0, 1.0,
                                doc="single -> double support once the lifted foot is less than "
                                    "this above the other (hysteresis; at most h0_m; the paper: "
                                    "h0_m)")
    lift_points: str = _spec("ankle_and_foot", choices=("ankle_and_foot", "lowest"),
                             doc="a foot is higher than the other only where its ankle AND its "
                                 "foot point are ('ankle_and_foot', so one jittering point lifts "
                                 "nothing), or by the lower of the two points ('lowest')")
    evidence: str = _spec("tracked", choices=("tracked", "tracked_or_inferred"),
                          doc="points that give evidence for lifts, walks and the leg filters: "
                              "only those the Kinect tracked, or inferred ones as well")
    turn_rule: str = _spec("hips_and_feet", choices=("hips_and_feet", "hips"),
                           doc="a turn needs the hips and the feet (the ankle line) to turn "
                               "('hips_and_feet': a hip twist on planted feet is no walk), or "
                               "the hips alone (the paper)")
    turn_feet_fraction: float = _spec(0.5, 0.0, 1.0,
                                      doc="with turn_rule = hips_and_feet: the ankle line must "
                                          "turn the same way by at least this fraction of "
                                          "omega0")


@dataclass(frozen=True)
class GaitConfig:
    max_step_x_m: float = _spec(0.04, 0.001, 0.2,
                                doc="longest forward/backward base motion per step (NAOqi "
                                    "MaxStepX default 0.040 m)")
    max_step_y_m: float = _spec(0.04, 0.001, 0.3,
                                doc="longest sideways base motion per step (NAOqi MaxStepY "
                                    "default 0.140 m between the feet, less their 0.100 m "
                                    "spacing at rest)")
    max_step_yaw_rad: float = _spec(0.349, 0.001, 1.0,
                                    doc="largest turn per step (NAOqi MaxStepTheta default "
                                        "0.349 rad)")
    step_duration_s: float = _spec(0.4, 0.05, 5.0, doc="duration of one step")


@dataclass(frozen=True)
class BalanceConfig:
    dt_s: float = _spec(0.02, 1e-4, 1.0, doc="QP period (paper: 20 ms)")
    safety_margin_m: float = _spec(0.01, 0.0, 0.05, doc="d_s: margin to the support polygon edge")
    feedback_gain_per_s: float = _spec(10.0, 0.0, 1000.0,
                                       doc="target velocity = d/dt target + gain * (target - q)")
    support_polygon: str = _spec("fsr", choices=("fsr", "sole"),
                                 doc="support rectangle per foot: inside the FSRs or the sole")
    com_shift_speed_m_s: float = _spec(0.1, 0.001, 10.0,
                                       doc="speed of the centre-of-mass shift before a lift")
    swing_lower_speed_m_s: float = _spec(0.05, 0.001, 10.0,
                                         doc="speed at which the swing foot is lowered to land")
    base_weight: float = _spec(1e-3, 0.0, 1e6, doc="QP cost weight of the floating-base velocity")
    com_task_weight: float = _spec(1e4, 0.0, 1e9,
                                   doc="QP cost weight of the COM-shift task ((m/s)^-2 against "
                                       "the joints' (rad/s)^-2)")
    com_shift_tolerance_m: float = _spec(0.003, 1e-5, 0.05,
                                         doc="the COM shift before a lift ends this close to the "
                                             "centre of the support foot")
    swing_task_weight: float = _spec(1e3, 0.0, 1e9,
                                     doc="QP cost weight of the swing-sole task while landing")
    landing_tilt_tolerance_rad: float = _spec(0.01, 1e-5, 0.5,
                                              doc="the swing sole is lowered once this close to "
                                                  "parallel to the ground")


@dataclass(frozen=True)
class FloorConfig:
    source: str = _spec("auto", choices=("auto", "given", "estimate", "camera"),
                        doc="the floor and vertical: the recording's floor plane where it has "
                            "one, else estimated ('auto'); only the given plane ('given'); "
                            "always estimated ('estimate'); or camera +y up, a level sensor "
                            "(the paper, 'camera')")
    straight_leg_rad: float = _spec(0.35, 0.01, 1.5,
                                    doc="frames whose legs are straight within this angle give "
                                        "the standing direction (the first vertical)")
    min_contact_spread_m: float = _spec(0.05, 0.005, 1.0,
                                        doc="the feet's floor contacts spread at least this much "
                                            "(1 sigma) along a direction make it horizontal")


@dataclass(frozen=True)
class EvaluationConfig:
    settle_tolerance_rad: float = _spec(0.05, 1e-6, 3.15,
                                        doc="the robot has reached the demonstrator's first "
                                            "pose once every arm and head joint has come this "
                                            "close to its target; earlier frames are not "
                                            "evaluated")
    max_settle_s: float = _spec(2.0, 0.0, 60.0,
                                doc="evaluation starts after at most this long, settled or not")


@dataclass(frozen=True)
class Config:
    floor: FloorConfig = field(default_factory=FloorConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    loops: LoopConfig = field(default_factory=LoopConfig)
    modes: ModeConfig = field(default_factory=ModeConfig)
    gait: GaitConfig = field(default_factory=GaitConfig)
    balance: BalanceConfig = field(default_factory=BalanceConfig)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        return dataclasses.asdict(self)


def _check_value(section: str, f: dataclasses.Field, value: Any, path: Path | None) -> Any:
    where = f"[{section}] {f.name}"
    expected = type(f.default)
    if expected is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if not isinstance(value, expected) or isinstance(value, bool) != isinstance(f.default, bool):
        raise ConfigError(f"{where} must be a {expected.__name__}, got {value!r}", path=path)
    meta = f.metadata
    if meta.get("choices") and value not in meta["choices"]:
        raise ConfigError(f"{where} must be one of {', '.join(meta['choices'])}, got {value!r}",
                          path=path)
    low, high = meta.get("low"), meta.get("high")
    if low is not None and not (low <= value <= high):
        raise ConfigError(f"{where} = {value!r} is out of range [{low}, {high}]", path=path)
    return value


def config_from_dict(data: dict[str, Any], path: Path | None = None) -> Config:
    sections = {f.name: f for f in dataclasses.fields(Config)}
    built = {}
    for section, values in data.items():
        if section not in sections:
            raise ConfigError(f"unknown section [{section}] (known: {', '.join(sections)})",
                              path=path)
        if not isinstance(values, dict):
            raise ConfigError(f"[{section}] must be a table", path=path)
        cls = sections[section].default_factory
        fields = {f.name: f for f in dataclasses.fields(cls)}
        kwargs = {}
        for key, value in values.items():
            if key not in fields:
                raise ConfigError(f"unknown key [{section}] {key} (known: {', '.join(fields)})",
                                  path=path)
            kwargs[key] = _check_value(section, fields[key], value, path)
        built[section] = cls(**kwargs)
    return Config(**built)


def load_config(path: str | Path | None) -> Config:
    """The default configuration, overridden by the TOML file at ``path`` if given."""
    if path is None:
        return Config()
    path = Path(path)
    if not path.exists():
        raise ConfigError("configuration file not found", path=path)
    if not path.is_file():
        raise ConfigError("is not a regular file (a TOML configuration file is needed)",
                          path=path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"cannot be read ({exc.strerror})", path=path) from None
    if b"\x00" in raw:
        raise ConfigError("binary content: not a TOML text file", path=path)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        from .ingest import utf8_error

        raise utf8_error(path, ".toml", ConfigError) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"not valid TOML: {exc}", path=path) from None
    except RecursionError:
        raise ConfigError("not valid TOML: values nested too deeply", path=path) from None
    return config_from_dict(data, path)


def default_config_toml() -> str:
    """The default configuration as a commented TOML document."""
    lines = ["# imitate-eval configuration: every key optional, defaults shown."]
    for section in dataclasses.fields(Config):
        lines.append(f"\n[{section.name}]")
        for f in dataclasses.fields(section.default_factory):
            value = f.default
            text = (f'"{value}"' if isinstance(value, str) else
                    str(value).lower() if isinstance(value, bool) else repr(value))
            lines.append(f"# {f.metadata['doc']}")
            lines.append(f"{f.name} = {text}")
    return "\n".join(lines) + "\n"
