"""Rigs: named cameras, their extrinsics ``T_ref_cam``, the depth camera and its depth scale.

A rig is read from a YAML rig file (schema ``directfusion.rig/1``, see CONVENTIONS.md) or from a
preset name (``tum-fr1``, ``tum-fr2``, ``tum-fr3``, ``d415-paper``). Loading validates every field
and names the bad one in its error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from directfusion.camera import FOCAL_RANGE, Distortion, Intrinsics, image_size_problem
from directfusion.errors import CaptureError, RigError, brief, positive_number
from directfusion.geometry import NonRigidError, as_rigid, inv_T, make_T
from directfusion.yamlfile import dump_yaml, read_yaml_mapping

__all__ = ["SCHEMA", "Camera", "Rig", "PRESETS", "load_rig", "resolve_rig"]

SCHEMA = "directfusion.rig/1"
_TOP_KEYS = {
    "schema", "name", "reference", "depth_camera", "color_camera", "depth_scale", "cameras",
    "extrinsics", "extrinsics_std", "notes",
}
# Metres per depth unit a rig may give: 1e-6 (a 16-bit image then spans 65 mm) to 1 (65 km);
# RealSense's depth units are 1e-4 to 1e-3, TUM's 2e-4.
DEPTH_SCALE_RANGE = (1e-6, 1.0)
_CAM_KEYS = {"width", "height", "fx", "fy", "cx", "cy", "distortion", "readout_s", "rms_px", "views", "std", "notes"}


@dataclass(frozen=True)
class Camera:
    """A named camera of a rig: its intrinsics and, when calibrated, the quality of that estimate.

    ``calibration`` holds what ``calibrate`` measured (``rms_px``, ``views``, ``std``: standard
    deviations of fx, fy, cx, cy, k1, k2, p1, p2, k3). ``readout_s``: a rolling-shutter camera's
    readout time from the first to the last image row, in seconds (0: global shutter, every row
    exposed at once); the ``tum-*`` presets' Kinect colour camera reads out in 25 ms.
    """

    name: str
    intrinsics: Intrinsics
    calibration: Mapping[str, Any] = field(default_factory=dict)
    readout_s: float = 0.0


class Rig:
    """Cameras with extrinsics, the depth camera and its depth scale (metres per unit).

    ``T_ref_cam[name]`` is the pose of camera ``name`` in the reference camera's frame; the
    reference camera's own pose is the identity.
    """

    def __init__(
        self,
        cameras: Mapping[str, Intrinsics | Camera],
        depth_camera: str,
        color_camera: str,
        depth_scale: float,
        T_ref_cam: Mapping[str, np.ndarray] | None = None,
        reference: str | None = None,
        name: str = "",
        extrinsics_std: Mapping[str, Any] | None = None,
    ):
        if not cameras:
            raise RigError("a rig needs at least one camera")
        self.cameras: dict[str, Camera] = {}
        for cam_name, c in cameras.items():
            self.cameras[cam_name] = c if isinstance(c, Camera) else Camera(cam_name, c)
        self.reference = reference if reference is not None else next(iter(self.cameras))
        for role, cam_name in (("reference", self.reference), ("depth_camera", depth_camera), ("color_camera", color_camera)):
            if cam_name not in self.cameras:
                raise RigError(f"{role}: {cam_name!r} is not one of the cameras ({', '.join(self.cameras)})")
        self.depth_camera = depth_camera
        self.color_camera = color_camera
        ds = positive_number(depth_scale, RigError, "depth_scale: must be a number (metres per depth unit)",
                             "depth_scale: must be a positive number (metres per depth unit)")
        lo, hi = DEPTH_SCALE_RANGE
        if not lo <= ds <= hi:
            raise RigError(f"depth_scale: {ds:g} metres per depth unit is outside [{lo:g}, {hi:g}] "
                           "(RealSense: 0.001, TUM: 0.0002)")
        self.depth_scale = ds
        self.name = name
        self.extrinsics_std = dict(extrinsics_std or {})
        T_ref_cam = dict(T_ref_cam or {})
        self.T_ref_cam: dict[str, np.ndarray] = {}
        for cam_name in self.cameras:
            if cam_name == self.reference:
                if cam_name in T_ref_cam and not np.allclose(T_ref_cam[cam_name], np.eye(4)):
                    raise RigError(f"extrinsics: the reference camera {cam_name!r} must have the identity pose")
                self.T_ref_cam[cam_name] = np.eye(4)
            elif cam_name in T_ref_cam:
                self.T_ref_cam[cam_name] = as_rigid(T_ref_cam[cam_name], f"T_{self.reference}_{cam_name}")
            else:
                raise RigError(f"extrinsics: T_{self.reference}_{cam_name} is missing")
        extra = set(T_ref_cam) - set(self.cameras)
        if extra:
            raise RigError(f"extrinsics given for unknown cameras: {', '.join(sorted(extra))}")

    # -- queries ------------------------------------------------------------------------------
    def intrinsics(self, camera: str) -> Intrinsics:
        if camera not in self.cameras:
            raise RigError(f"rig has no camera {camera!r} (cameras: {', '.join(self.cameras)})")
        return self.cameras[camera].intrinsics

    @property
    def depth(self) -> Intrinsics:
        """Intrinsics of the camera whose pixel grid the depth images are in."""
        return self.cameras[self.depth_camera].intrinsics

    @property
    def color(self) -> Intrinsics:
        """Intrinsics of the colour camera."""
        return self.cameras[self.color_camera].intrinsics

    def T(self, a: str, b: str) -> np.ndarray:
        """``T_a_b``: maps points in camera b's frame to camera a's frame."""
        for c in (a, b):
            if c not in self.cameras:
                raise RigError(f"rig has no camera {c!r} (cameras: {', '.join(self.cameras)})")
        return inv_T(self.T_ref_cam[a]) @ self.T_ref_cam[b]

    @property
    def T_color_depth(self) -> np.ndarray:
        """Maps depth-camera points into the colour camera frame (identity when registered)."""
        return self.T(self.color_camera, self.depth_camera)

    @property
    def registered(self) -> bool:
        """True when depth images already lie on the colour camera's pixel grid."""
        return self.depth_camera == self.color_camera

    def require_registered(self, path: str | Path | None = None) -> None:
        """Raise :class:`CaptureError` (naming ``path``, the capture) unless depth lies on the colour
        camera's grid: tracking, fusion and reconstruction work on registered frames only."""
        if not self.registered:
            raise CaptureError(
                f"depth (camera {self.depth_camera!r}) is not registered to colour (camera {self.color_camera!r}); "
                "run `directfusion align` on the capture first and use the aligned capture folder", path,
            )

    def registered_to_color(self, name: str | None = None) -> "Rig":
        """The rig of a capture whose depth was registered to the colour camera (``align`` output)."""
        return Rig(
            self.cameras,
            depth_camera=self.color_camera,
            color_camera=self.color_camera,
            depth_scale=self.depth_scale,
            T_ref_cam=self.T_ref_cam,
            reference=self.reference,
            name=name if name is not None else (f"{self.name} (depth registered to {self.color_camera})" if self.name else ""),
            extrinsics_std=self.extrinsics_std,
        )

    def with_camera(self, camera: str, intrinsics: Intrinsics) -> "Rig":
        """A copy with one camera's intrinsics replaced."""
        cams = dict(self.cameras)
        old = cams.get(camera)
        cams[camera] = Camera(camera, intrinsics, old.calibration if old else {}, old.readout_s if old else 0.0)
        return Rig(cams, self.depth_camera, self.color_camera, self.depth_scale, self.T_ref_cam,
                   self.reference, self.name, self.extrinsics_std)

    # -- serialisation ------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        cams: dict[str, Any] = {}
        for cam_name, cam in self.cameras.items():
            d = cam.intrinsics.to_dict()
            if cam.readout_s:
                d["readout_s"] = float(cam.readout_s)
            for k, v in cam.calibration.items():
                d[k] = _plain(v)
            cams[cam_name] = d
        out: dict[str, Any] = {
            "schema": SCHEMA,
            "name": self.name,
            "reference": self.reference,
            "depth_camera": self.depth_camera,
            "color_camera": self.color_camera,
            "depth_scale": self.depth_scale,
            "cameras": cams,
            "extrinsics": {
                f"T_{self.reference}_{c}": [[float(x) for x in row] for row in self.T_ref_cam[c]]
                for c in self.cameras
                if c != self.reference
            },
        }
        if self.extrinsics_std:
            out["extrinsics_std"] = _plain(self.extrinsics_std)
        return out

    def to_yaml(self) -> str:
        """The rig file's text (written by ``directfusion.io.atomic.atomic_write_text``: the core writes no file)."""
        return "# directfusion rig file (see CONVENTIONS.md)\n" + dump_yaml(self.to_dict(), default_flow_style=None, width=120)

    @classmethod
    def from_dict(cls, d: Any, source: str = "rig") -> "Rig":
        """Build a rig from its parsed YAML; every error names ``source`` and the field."""
        try:
            return _rig_from_dict(d)
        except RigError as e:
            raise RigError(e.problem, source) from None
        except NonRigidError as e:
            raise RigError(e.problem, source) from None

    @classmethod
    def load(cls, path: str | Path) -> "Rig":
        path = Path(path)
        if not path.exists():
            raise RigError("rig file not found", path)
        if path.is_dir():
            if (path / "rig.yaml").is_file():
                path = path / "rig.yaml"
            else:
                raise RigError("is a folder without rig.yaml", path)
        return cls.from_dict(read_yaml_mapping(path, RigError, "rig file"), str(path))

    def __repr__(self) -> str:
        return (
            f"Rig({self.name!r}, cameras={list(self.cameras)}, depth={self.depth_camera}, "
            f"color={self.color_camera}, depth_scale={self.depth_scale:g})"
        )


def _plain(v: Any) -> Any:
    """numpy scalars/arrays -> plain Python for YAML."""
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return v


def _num(v: Any, field_name: str, positive: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise RigError(f"{field_name}: must be a number, got {brief(v)}")
    fv = float(v)
    if not math.isfinite(fv):
        raise RigError(f"{field_name}: must be finite, got {brief(v)}")
    if positive and fv <= 0:
        raise RigError(f"{field_name}: must be positive, got {brief(v)}")
    return fv


def _int(v: Any, field_name: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
        raise RigError(f"{field_name}: must be a positive integer, got {brief(v)}")
    return v


def _matrix4(v: Any, field_name: str) -> np.ndarray:
    if not isinstance(v, list) or len(v) != 4 or not all(isinstance(r, list) and len(r) == 4 for r in v):
        raise RigError(f"{field_name}: must be a 4x4 matrix (list of 4 rows of 4 numbers)")
    vals = [[_num(x, f"{field_name}[{i}][{j}]") for j, x in enumerate(r)] for i, r in enumerate(v)]
    try:
        return as_rigid(np.array(vals), field_name)
    except NonRigidError as e:
        raise RigError(e.problem) from None


def _camera_from_dict(cam_name: str, c: Any) -> Camera:
    where = f"cameras.{cam_name}"
    if not isinstance(c, dict):
        raise RigError(f"{where}: must be a mapping")
    unknown = set(c) - _CAM_KEYS
    if unknown:
        raise RigError(f"{where}: unknown field(s) {', '.join(sorted(map(str, unknown)))}")
    for k in ("width", "height", "fx", "fy", "cx", "cy"):
        if k not in c:
            raise RigError(f"{where}.{k}: missing")
    width = _int(c["width"], f"{where}.width")
    height = _int(c["height"], f"{where}.height")
    too_large = image_size_problem(width, height)
    if too_large:
        raise RigError(f"{where}: {too_large}")
    fx = _num(c["fx"], f"{where}.fx", positive=True)
    fy = _num(c["fy"], f"{where}.fy", positive=True)
    cx = _num(c["cx"], f"{where}.cx")
    cy = _num(c["cy"], f"{where}.cy")
    dist = c.get("distortion", {"model": "none"})
    if not isinstance(dist, dict):
        raise RigError(f"{where}.distortion: must be a mapping with model and coeffs")
    model = dist.get("model", "none")
    coeffs = dist.get("coeffs", []) or []
    if not isinstance(coeffs, list):
        raise RigError(f"{where}.distortion.coeffs: must be a list of numbers")
    coeffs = [_num(x, f"{where}.distortion.coeffs[{i}]") for i, x in enumerate(coeffs)]
    side = max(width, height)
    for k, f in (("fx", fx), ("fy", fy)):
        lo, hi = FOCAL_RANGE[0] * side, FOCAL_RANGE[1] * side
        if not lo <= f <= hi:
            raise RigError(f"{where}.{k}: {f:g} pixels is not a focal length of a {width}x{height} camera "
                           f"(expected {lo:g} to {hi:g})")
    for k, p, n in (("cx", cx, width), ("cy", cy, height)):
        if not -n <= p <= 2 * n:
            raise RigError(f"{where}.{k}: the principal point {p:g} lies more than an image size outside the "
                           f"image (expected {-n} to {2 * n})")
    try:
        distortion = Distortion(str(model), tuple(coeffs))
    except RigError as e:
        raise RigError(f"{where}.distortion: {e.problem}") from None
    try:
        intr = Intrinsics(width, height, fx, fy, cx, cy, distortion)
    except RigError as e:
        raise RigError(f"{where}: {e.problem}") from None
    calib = {k: c[k] for k in ("rms_px", "views", "std", "notes") if k in c}
    readout = _num(c.get("readout_s", 0.0), f"{where}.readout_s")
    if not 0.0 <= readout < 1.0:
        raise RigError(f"{where}.readout_s: must be in [0, 1) seconds (0: global shutter), got {readout}")
    return Camera(cam_name, intr, calib, readout)


def _rig_from_dict(d: Any) -> Rig:
    if not isinstance(d, dict):
        raise RigError("not a rig file: expected a YAML mapping at the top level")
    schema = d.get("schema")
    if schema is None:
        raise RigError(f"schema: missing (expected {SCHEMA!r})")
    if schema != SCHEMA:
        raise RigError(f"schema: unsupported version {brief(schema)}; this directfusion reads {SCHEMA!r}")
    unknown = set(d) - _TOP_KEYS
    if unknown:
        raise RigError(f"unknown field(s) {', '.join(sorted(map(str, unknown)))}")
    cams_d = d.get("cameras")
    if not isinstance(cams_d, dict) or not cams_d:
        raise RigError("cameras: must be a non-empty mapping of camera name to intrinsics")
    cameras = {str(n): _camera_from_dict(str(n), c) for n, c in cams_d.items()}
    reference = str(d.get("reference", next(iter(cameras))))
    if reference not in cameras:
        raise RigError(f"reference: {brief(reference)} is not one of the cameras ({', '.join(cameras)})")
    for key in ("depth_camera", "color_camera", "depth_scale"):
        if key not in d:
            raise RigError(f"{key}: missing")
    depth_scale = _num(d["depth_scale"], "depth_scale", positive=True)
    ext = d.get("extrinsics") or {}
    if not isinstance(ext, dict):
        raise RigError("extrinsics: must be a mapping of T_<reference>_<camera> to 4x4 matrices")
    T_ref_cam: dict[str, np.ndarray] = {}
    prefix = f"T_{reference}_"
    for key, val in ext.items():
        key = str(key)
        if not key.startswith(prefix) or key[len(prefix):] not in cameras:
            raise RigError(f"extrinsics.{key}: expected keys T_{reference}_<camera> for cameras {', '.join(cameras)}")
        T_ref_cam[key[len(prefix):]] = _matrix4(val, f"extrinsics.{key}")
    for cam_name in cameras:
        if cam_name != reference and cam_name not in T_ref_cam:
            raise RigError(f"extrinsics.T_{reference}_{cam_name}: missing")
    std = d.get("extrinsics_std") or {}
    if not isinstance(std, dict):
        raise RigError("extrinsics_std: must be a mapping")
    return Rig(
        cameras,
        depth_camera=str(d["depth_camera"]),
        color_camera=str(d["color_camera"]),
        depth_scale=depth_scale,
        T_ref_cam=T_ref_cam,
        reference=reference,
        name=str(d.get("name") or ""),
        extrinsics_std=std,
    )


# -- presets ------------------------------------------------------------------------------------
# The Kinect's colour camera is a rolling shutter. Physics bounds its readout time only from above
# (at most one frame period, 33 ms at 30 Hz, less the vertical blanking, which no datasheet of the
# TUM sensors gives); the 25 ms of the presets is the value that made keyframe-to-keyframe ORB +
# PnP constraints agree best with the ground truth of fr1/rpy frames 0-199, i.e. it was FITTED
# there (KINECT_NOTES, carried in the presets' camera notes and said in the README).
KINECT_READOUT_S = 0.025
KINECT_NOTES = ("readout_s 0.025 fitted on TUM fr1/rpy frames 0-199 (ORB + PnP keyframe constraints against the "
                "ground truth); physics bounds it only by the 33 ms frame period. reconstruct's 4-degree keyframe "
                "spacing and its rolling-shutter back-end neighbour counts were chosen on the same frames.")


def _tum(name: str, fx, fy, cx, cy, coeffs) -> Rig:
    model = "plumb_bob" if any(coeffs) else "none"
    intr = Intrinsics(640, 480, fx, fy, cx, cy, Distortion(model, tuple(coeffs) if any(coeffs) else ()))
    cam = Camera("rgb", intr, {"notes": KINECT_NOTES}, readout_s=KINECT_READOUT_S)
    return Rig({"rgb": cam}, depth_camera="rgb", color_camera="rgb", depth_scale=1 / 5000.0, name=name)


def _d415_paper() -> Rig:
    K_ir = dict(fx=594.123, fy=594.123, cx=328.46, cy=221.199)
    left = Intrinsics(640, 480, **K_ir)
    right = Intrinsics(640, 480, **K_ir)
    rgb = Intrinsics(640, 480, fx=616.409, fy=615.933, cx=309.112, cy=235.685)
    # The paper's (R, t)_{c|l} are T_c_left (see CONVENTIONS.md); rig files hold T_left_c.
    T_right_left = make_T(np.eye(3), [-0.0550154, 0.0, 0.0])
    R_rgb_left = np.array(
        [[0.999983, -0.002377, -0.005385], [-0.002388, 0.999995, 0.002101], [0.005380, -0.002114, 0.999983]]
    )
    T_rgb_left = as_rigid(make_T(R_rgb_left, [0.014668, 0.0000698, -0.000152]), "d415-paper T_rgb_left")
    return Rig(
        {"left": left, "right": right, "rgb": rgb},
        depth_camera="left",
        color_camera="rgb",
        depth_scale=0.001,
        T_ref_cam={"right": inv_T(T_right_left), "rgb": inv_T(T_rgb_left)},
        reference="left",
        name="d415-paper (Niu et al. 2021, eqs. 3-5)",
    )


PRESETS = {
    "tum-fr1": lambda: _tum("tum-fr1 (TUM RGB-D freiburg1 Kinect)", 517.306408, 516.469215, 318.643040, 255.313989,
                            [0.262383, -0.953104, -0.005358, 0.002628, 1.163314]),
    "tum-fr2": lambda: _tum("tum-fr2 (TUM RGB-D freiburg2 Kinect)", 520.908620, 521.007327, 325.141442, 249.701764,
                            [0.231222, -0.784899, -0.003257, -0.000105, 0.917205]),
    "tum-fr3": lambda: _tum("tum-fr3 (TUM RGB-D freiburg3 Kinect, undistorted)", 535.4, 539.2, 320.1, 247.6, [0, 0, 0, 0, 0]),
    "d415-paper": _d415_paper,
}


def load_rig(spec: str | Path) -> Rig:
    """A rig from a preset name or a rig file path (or a folder holding ``rig.yaml``)."""
    s = str(spec)
    if s in PRESETS:
        return PRESETS[s]()
    p = Path(s)
    if not p.exists() and "/" not in s and not s.endswith((".yaml", ".yml")):
        raise RigError(f"unknown rig preset {s!r}; presets: {', '.join(PRESETS)} (or give a rig file path)")
    return Rig.load(p)


def resolve_rig(spec: str | Path | Rig | None, default: Rig | None = None) -> Rig | None:
    """``spec`` (preset, path or Rig) when given, else ``default``."""
    if spec is None:
        return default
    if isinstance(spec, Rig):
        return spec
    return load_rig(spec)
