"""The rig file: one human-editable YAML file that calibration writes and tracking reads.

Layout (SI units; transforms are 4x4 nested lists, ``T_a_b`` maps b into a)::

    name: virtual-rig
    provenance: calibrated | simulator-truth | ...   # free text, shown in reports
    bus: {port: null, baudrate: 1000000, protocol: 2.0}
    cameras:
      cam0: {K: 3x3, dist: [..], image_size: [w, h]}
    gimbals:
      gimbal0:
        camera: cam0
        T_world_gimbal: 4x4
        M_gimbal_cam: 4x4          # camera pose at θ_pan = θ_tilt = 0
        pan:  {servo_id, omega, q_m, zero_ticks, sign, gear_ratio, limits_rad, backlash_rad}
        tilt: {...}
    T_world_crane: 4x4 or null
    crane_arm:                     # or null: the boom as one rigid arm (crane frame), see CraneArm
      {pivot_radius_m, pivot_height_m, arm_length_m, arm_angle_offset_rad, source}
    boards: {NAME: {...}}          # board definitions, see vision.boards
    alarms:                        # optional: thresholds of the live status' alarms, see Alarms
      {max_tip_sigma_m, target_lost_s, servo_silent_s, camera_stall_s, camera_drop_window_s}

Validation names the bad field, e.g. ``rig.yaml: gimbals.gimbal0.pan.omega: expected 3 numbers``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from vision.camera import CameraModel
from vision.errors import InputError
from vision.gimbal import AxisModel, GimbalModel
from vision.transforms import check_T


def load_yaml_file(path: str | Path, what: str):
    """Parse a YAML file; a missing, binary or malformed file is an InputError naming it."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{what} not found: {path}")
    try:
        return yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise InputError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text (YAML) file") from None


def _array(d: dict, key: str, shape: tuple, where: str) -> np.ndarray:
    if key not in d:
        raise InputError(f"{where}.{key}: missing")
    try:
        a = np.asarray(d[key], dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{where}.{key}: expected numbers, got {d[key]!r}") from None
    if a.shape != shape:
        raise InputError(f"{where}.{key}: expected shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{where}.{key}: contains NaN or infinity")
    return a


def _transform(d: dict, key: str, where: str) -> np.ndarray:
    T = _array(d, key, (4, 4), where)
    try:
        return check_T(T, f"{where}.{key}")
    except ValueError as exc:
        raise InputError(str(exc)) from None


def _check_keys(d: dict, allowed, where: str) -> None:
    """A misspelt field would silently fall back to its default: name it instead."""
    unknown = sorted(str(k) for k in set(d) - set(allowed))
    if unknown:
        raise InputError(f"{where}: unknown field(s) {unknown}; expected some of {sorted(allowed)}")


_TOP_KEYS = ("name", "provenance", "bus", "cameras", "gimbals", "T_world_crane", "crane_arm", "boards", "alarms",
             "camera_time_offsets")
_GIMBAL_KEYS = ("camera", "T_world_gimbal", "M_gimbal_cam", "pan", "tilt")
_CAMERA_KEYS = ("K", "dist", "image_size")


def _axis_keys() -> set[str]:
    return set(AxisModel(servo_id=1, omega=[0, 0, 1], q_m=[0, 0, 0]).to_dict())


#: calibrated error models of an axis, passed to AxisModel as written (it validates them)
_AXIS_MODEL_EXTRA = ("backlash_sigma_rad", "gravity_flank", "encoder_fourier_ticks", "encoder_fourier_sigma_ticks",
                     "gear_fourier_ticks", "gear_fourier_sigma_ticks")


def _axis(d: Any, where: str) -> AxisModel:
    if not isinstance(d, dict):
        raise InputError(f"{where}: expected a mapping")
    _check_keys(d, _axis_keys(), where)
    try:
        sid = int(d["servo_id"])
    except KeyError:
        raise InputError(f"{where}.servo_id: missing") from None
    except (TypeError, ValueError):
        raise InputError(f"{where}.servo_id: expected an integer, got {d['servo_id']!r}") from None
    if not 0 <= sid <= 252:
        raise InputError(f"{where}.servo_id: DYNAMIXEL ids are 0..252, got {sid}")
    omega = _array(d, "omega", (3,), where)
    if np.linalg.norm(omega) < 1e-9:
        raise InputError(f"{where}.omega: must be a non-zero direction")
    try:
        return AxisModel(
            servo_id=sid,
            omega=omega,
            q_m=_array(d, "q_m", (3,), where),
            zero_ticks=float(d.get("zero_ticks", 0.0)),
            sign=int(d.get("sign", 1)),
            gear_ratio=float(d.get("gear_ratio", 1.0)),
            limits_rad=tuple(d.get("limits_rad", (-np.pi, np.pi))),
            backlash_rad=float(d.get("backlash_rad", 0.0)),
            **{k: d[k] for k in _AXIS_MODEL_EXTRA if k in d},
        )
    except (TypeError, ValueError) as exc:
        raise InputError(f"{where}: {exc}") from None


def _time_offsets(d: Any, cameras: dict, where: str) -> dict:
    if d is None:
        return {}
    if not isinstance(d, dict):
        raise InputError(f"{where}: camera_time_offsets: expected a mapping camera -> {{offset_s, sigma_s}}")
    out = {}
    for k, v in d.items():
        if k not in cameras or not isinstance(v, dict) or "offset_s" not in v:
            raise InputError(f"{where}: camera_time_offsets.{k}: expected one of the cameras {sorted(cameras)} "
                             f"with offset_s (and sigma_s), got {v!r}")
        out[str(k)] = {"offset_s": float(v["offset_s"]), "sigma_s": float(v.get("sigma_s", 0.0))}
    return out


@dataclass(frozen=True)
class CraneArm:
    """The crane's boom as one rigid arm from the lift pivot to the tracked tip (crane frame).

    ``radius(b) = pivot_radius_m + arm_length_m cos(b - arm_angle_offset_rad)``,
    ``height(b) = pivot_height_m + arm_length_m sin(b - arm_angle_offset_rad)``, b = the boom
    angle as the crane reports it. Calibration step 4 writes it (pivot and length from the lift
    circle, the offset from the boom angles the operator set); ``source`` says where it came
    from (e.g. "calibration step 4" or "data sheet").
    """

    pivot_radius_m: float
    pivot_height_m: float
    arm_length_m: float
    arm_angle_offset_rad: float
    source: str = ""

    def to_dict(self) -> dict:
        return {"pivot_radius_m": self.pivot_radius_m, "pivot_height_m": self.pivot_height_m,
                "arm_length_m": self.arm_length_m, "arm_angle_offset_rad": self.arm_angle_offset_rad,
                "source": self.source}

    @classmethod
    def from_dict(cls, d: Any, where: str) -> CraneArm:
        if not isinstance(d, dict):
            raise InputError(f"{where}: expected a mapping with pivot_radius_m, pivot_height_m, "
                             f"arm_length_m, arm_angle_offset_rad, got {d!r}")
        vals = {}
        for key in ("pivot_radius_m", "pivot_height_m", "arm_length_m", "arm_angle_offset_rad"):
            if key not in d:
                raise InputError(f"{where}.{key}: missing")
            try:
                vals[key] = float(d[key])
            except (TypeError, ValueError):
                raise InputError(f"{where}.{key}: expected a number, got {d[key]!r}") from None
            if not np.isfinite(vals[key]):
                raise InputError(f"{where}.{key}: not finite")
        if vals["arm_length_m"] <= 0:
            raise InputError(f"{where}.arm_length_m: must be positive, got {vals['arm_length_m']}")
        unknown = set(d) - set(vals) - {"source"}
        if unknown:
            raise InputError(f"{where}: unknown field(s) {sorted(unknown)}")
        return cls(**vals, source=str(d.get("source", "")))


@dataclass(frozen=True)
class Alarms:
    """Thresholds of the tracker's alarms (the rig file's optional ``alarms:`` section; every
    field optional, the defaults below).

    max_tip_sigma_m : the tip estimate's 1-sigma (largest axis of the filter's covariance) above
        which the estimate is flagged uncertain [m].
    target_lost_s : no measured tip for this long -> target lost [s].
    servo_silent_s : a gimbal's servos silent this long -> servo silent [s].
    camera_stall_s : no new frame from a camera for this long (stopped, frozen, clock going
        back) -> camera stalled [s].
    camera_drop_window_s : a camera that dropped frames within this window -> camera drops [s].
    """

    max_tip_sigma_m: float = 0.01
    target_lost_s: float = 0.5
    servo_silent_s: float = 0.25
    camera_stall_s: float = 0.5
    camera_drop_window_s: float = 2.0

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}

    @classmethod
    def from_dict(cls, d: Any, where: str) -> Alarms:
        if not isinstance(d, dict):
            raise InputError(f"{where}: expected a mapping of {sorted(cls.__dataclass_fields__)}, got {d!r}")
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise InputError(f"{where}: unknown field(s) {sorted(unknown)}")
        vals = {}
        for key, v in d.items():
            try:
                vals[key] = float(v)
            except (TypeError, ValueError):
                raise InputError(f"{where}.{key}: expected a number, got {v!r}") from None
            if not (np.isfinite(vals[key]) and vals[key] > 0):
                raise InputError(f"{where}.{key}: must be a positive number, got {v!r}")
        return cls(**vals)


@dataclass
class Rig:
    """Everything the pipeline knows about a rig (never the simulator's truth)."""

    name: str
    cameras: dict[str, CameraModel]
    gimbals: dict[str, GimbalModel]
    provenance: str = ""
    bus: dict = field(default_factory=lambda: {"port": None, "baudrate": 1_000_000, "protocol": 2.0})
    T_world_crane: np.ndarray | None = None
    boards: dict[str, dict] = field(default_factory=dict)
    crane_arm: CraneArm | None = None
    alarms: Alarms = field(default_factory=Alarms)
    #: {camera: {"offset_s": frame stamp minus true mid-exposure, "sigma_s": ...}} (calibrated)
    camera_time_offsets: dict[str, dict] = field(default_factory=dict)

    def camera_of(self, gimbal: str) -> CameraModel:
        return self.cameras[self.gimbals[gimbal].camera]

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict:
        d = self._to_dict()
        if self.alarms != Alarms():  # the section is optional: written only when not the defaults
            d["alarms"] = self.alarms.to_dict()
        return d

    def _to_dict(self) -> dict:
        return {
            "name": self.name,
            "provenance": self.provenance,
            "bus": dict(self.bus),
            "cameras": {k: c.to_dict() for k, c in self.cameras.items()},
            "gimbals": {
                k: {
                    "camera": g.camera,
                    "T_world_gimbal": g.T_world_gimbal.tolist(),
                    "M_gimbal_cam": g.M_gimbal_cam.tolist(),
                    "pan": g.pan.to_dict(),
                    "tilt": g.tilt.to_dict(),
                }
                for k, g in self.gimbals.items()
            },
            "T_world_crane": None if self.T_world_crane is None else np.asarray(self.T_world_crane).tolist(),
            "crane_arm": None if self.crane_arm is None else self.crane_arm.to_dict(),
            "boards": self.boards,
            "camera_time_offsets": {k: {kk: float(vv) for kk, vv in v.items()} for k, v in self.camera_time_offsets.items()},
        }

    @classmethod
    def from_dict(cls, d: Any, where: str = "rig") -> Rig:
        if not isinstance(d, dict):
            raise InputError(f"{where}: expected a YAML mapping at the top level")
        for key in ("cameras", "gimbals"):
            if not isinstance(d.get(key), dict) or not d[key]:
                raise InputError(f"{where}: field '{key}' is missing or empty")
        _check_keys(d, _TOP_KEYS, where)
        for k, v in d["cameras"].items():
            if isinstance(v, dict):
                _check_keys(v, _CAMERA_KEYS, f"{where}: cameras.{k}")
        cameras = {str(k): CameraModel.from_dict(v, f"{where}: cameras.{k}") for k, v in d["cameras"].items()}
        gimbals = {}
        for k, g in d["gimbals"].items():
            w = f"{where}: gimbals.{k}"
            if not isinstance(g, dict):
                raise InputError(f"{w}: expected a mapping")
            _check_keys(g, _GIMBAL_KEYS, w)
            cam = g.get("camera")
            if cam not in cameras:
                raise InputError(f"{w}.camera: '{cam}' is not one of the cameras {sorted(cameras)}")
            gimbals[str(k)] = GimbalModel(
                camera=str(cam),
                pan=_axis(g.get("pan"), f"{w}.pan"),
                tilt=_axis(g.get("tilt"), f"{w}.tilt"),
                M_gimbal_cam=_transform(g, "M_gimbal_cam", w),
                T_world_gimbal=_transform(g, "T_world_gimbal", w),
            )
        ids = [a.servo_id for g in gimbals.values() for a in (g.pan, g.tilt)]
        if len(set(ids)) != len(ids):
            raise InputError(f"{where}: gimbals: servo ids must be unique across the rig, got {ids}")
        T_crane = d.get("T_world_crane")
        if T_crane is not None:
            T_crane = _transform(d, "T_world_crane", where)
        arm = d.get("crane_arm")
        if arm is not None:
            arm = CraneArm.from_dict(arm, f"{where}: crane_arm")
        boards = d.get("boards") or {}
        if not isinstance(boards, dict):
            raise InputError(f"{where}: boards: expected a mapping of board name to definition")
        bus = d.get("bus") or {}
        if not isinstance(bus, dict):
            raise InputError(f"{where}: bus: expected a mapping with port, baudrate, protocol, got {bus!r}")
        bus = {"port": None, "baudrate": 1_000_000, "protocol": 2.0, **bus}
        alarms = Alarms() if d.get("alarms") is None else Alarms.from_dict(d["alarms"], f"{where}: alarms")
        return cls(
            name=str(d.get("name", "rig")),
            provenance=str(d.get("provenance", "")),
            cameras=cameras,
            gimbals=gimbals,
            bus=bus,
            T_world_crane=T_crane,
            boards=boards,
            crane_arm=arm,
            alarms=alarms,
            camera_time_offsets=_time_offsets(d.get("camera_time_offsets"), cameras, where),
        )

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        text = yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=None, width=120)
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(f"# stereotrack rig file ({self.provenance or 'unspecified provenance'})\n" + text)
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> Rig:
        path = Path(path)
        data = load_yaml_file(path, "rig file")
        return cls.from_dict(data, str(path))
