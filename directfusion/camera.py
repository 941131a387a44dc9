"""Camera intrinsics and lens distortion models (float64 numpy).

See CONVENTIONS.md, "Cameras and distortion". Two forward formulas cover the five models:

* OpenCV's radial-tangential (``plumb_bob``, librealsense ``brown_conrady``)::

      r² = x² + y²,  f = 1 + k1 r² + k2 r⁴ + k3 r⁶
      x' = x f + 2 p1 x y + p2 (r² + 2x²),   y' = y f + 2 p2 x y + p1 (r² + 2y²)

* librealsense's ``modified_brown_conrady`` / ``inverse_brown_conrady`` projection: the tangential
  terms are evaluated at the radially distorted point (x f, y f) with the undistorted r²::

      x' = x f + 2 p1 (x f)(y f) + p2 (r² + 2 (x f)²), ...

  librealsense's deprojection for ``inverse_brown_conrady`` is the fixed-point inverse of that
  formula, so ``project`` and ``unproject`` are mutual inverses for every model here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from directfusion.errors import RigError, brief

__all__ = ["DISTORTION_MODELS", "Distortion", "Intrinsics", "MAX_IMAGE_SIDE", "MAX_IMAGE_PIXELS", "FOCAL_RANGE", "image_size_problem"]

# The largest image any stage takes (CONVENTIONS.md, "Cameras and distortion"): a camera of a rig,
# an image read from a file (its header is checked before it is decoded). 4096 x 3072 is the
# largest colour mode of the RGB-D cameras we know (Azure Kinect); RealSense colour is at most
# 1920 x 1080, depth 1280 x 720. A bigger image costs gigabytes and minutes before anything can
# say it does not fit.
MAX_IMAGE_SIDE = 8192
MAX_IMAGE_PIXELS = 4096 * 3072
# Focal lengths a rig file may give, in units of the camera's larger image side: 0.01 is a field
# of view of 179.4 degrees (beyond what a pinhole model can describe), 1000 one of 0.06 degrees.
FOCAL_RANGE = (0.01, 1000.0)


def image_size_problem(width: int, height: int) -> str | None:
    """Why an image of ``width`` x ``height`` pixels is too large for directfusion, or None."""
    if max(width, height) > MAX_IMAGE_SIDE:
        return f"{width}x{height} pixels: a side is longer than directfusion takes ({MAX_IMAGE_SIDE})"
    if width * height > MAX_IMAGE_PIXELS:
        return (f"{width}x{height} is {width * height / 1e6:.1f} megapixels, more than directfusion takes "
                f"({MAX_IMAGE_PIXELS / 1e6:.1f}, e.g. 4096x3072)")
    return None

DISTORTION_MODELS = (
    "none",
    "plumb_bob",
    "brown_conrady",
    "modified_brown_conrady",
    "inverse_brown_conrady",
)
_OPENCV_FORM = ("plumb_bob", "brown_conrady")
_RS_MODIFIED_FORM = ("modified_brown_conrady", "inverse_brown_conrady")


@dataclass(frozen=True)
class Distortion:
    """A lens distortion model and its coefficients ``(k1, k2, p1, p2, k3)``."""

    model: str = "none"
    coeffs: tuple[float, ...] = ()

    def __post_init__(self):
        if self.model not in DISTORTION_MODELS:
            raise RigError(
                f"unknown distortion model {self.model!r}; expected one of {', '.join(DISTORTION_MODELS)}"
            )
        c = tuple(float(v) for v in self.coeffs)
        if self.model == "none":
            if any(v != 0.0 for v in c):
                raise RigError("distortion model 'none' takes no coefficients")
            c = ()
        else:
            if len(c) > 5:
                raise RigError(f"distortion model {self.model!r} takes at most 5 coefficients (k1 k2 p1 p2 k3), got {len(c)}")
            c = c + (0.0,) * (5 - len(c))
            if not all(np.isfinite(c)):
                raise RigError("distortion coefficients must be finite")
        object.__setattr__(self, "coeffs", c)

    @property
    def is_identity(self) -> bool:
        return self.model == "none" or not any(self.coeffs)

    def as_array(self) -> np.ndarray:
        """Coefficients ``(5,)`` ``k1 k2 p1 p2 k3`` (zeros for ``none``), as OpenCV takes them."""
        return np.asarray(self.coeffs if self.coeffs else (0.0,) * 5, dtype=np.float64)

    def distort(self, xy: np.ndarray) -> np.ndarray:
        """Apply the forward model to normalised coordinates ``(..., 2)``."""
        xy = np.asarray(xy, dtype=np.float64)
        if self.is_identity:
            return xy
        k1, k2, p1, p2, k3 = self.coeffs
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        f = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xf, yf = x * f, y * f
        if self.model in _OPENCV_FORM:
            tx, ty = x, y
        else:  # librealsense modified / inverse Brown-Conrady
            tx, ty = xf, yf
        xd = xf + 2 * p1 * tx * ty + p2 * (r2 + 2 * tx * tx)
        yd = yf + 2 * p2 * tx * ty + p1 * (r2 + 2 * ty * ty)
        return np.stack([xd, yd], axis=-1)

    def undistort(self, xy_d: np.ndarray, iterations: int = 20) -> np.ndarray:
        """Invert :meth:`distort` on normalised coordinates ``(..., 2)``.

        Fixed-point iteration (as OpenCV and librealsense do) followed by Newton steps with a
        numerical Jacobian, so that ``distort(undistort(x)) == x`` to ~1e-12 inside the image.
        """
        xy_d = np.asarray(xy_d, dtype=np.float64)
        if self.is_identity:
            return xy_d
        k1, k2, p1, p2, k3 = self.coeffs
        xy = xy_d.copy()
        for _ in range(iterations):
            x, y = xy[..., 0], xy[..., 1]
            r2 = x * x + y * y
            f = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
            if self.model in _OPENCV_FORM:
                tx, ty = x, y
            else:
                tx, ty = x * f, y * f
            dx = 2 * p1 * tx * ty + p2 * (r2 + 2 * tx * tx)
            dy = 2 * p2 * tx * ty + p1 * (r2 + 2 * ty * ty)
            f = np.where(np.abs(f) < 1e-6, 1e-6, f)
            xy = np.stack([(xy_d[..., 0] - dx) / f, (xy_d[..., 1] - dy) / f], axis=-1)
        h = 1e-7
        for _ in range(3):  # Newton polish
            r = self.distort(xy) - xy_d
            jx = (self.distort(xy + [h, 0.0]) - self.distort(xy - [h, 0.0])) / (2 * h)
            jy = (self.distort(xy + [0.0, h]) - self.distort(xy - [0.0, h])) / (2 * h)
            a, c = jx[..., 0], jx[..., 1]
            b, d = jy[..., 0], jy[..., 1]
            det = a * d - b * c
            det = np.where(np.abs(det) < 1e-12, 1e-12, det)
            step_x = (d * r[..., 0] - b * r[..., 1]) / det
            step_y = (-c * r[..., 0] + a * r[..., 1]) / det
            xy = xy - np.stack([step_x, step_y], axis=-1)
        return xy

    def to_dict(self) -> dict[str, Any]:
        return {"model": self.model, "coeffs": [float(c) for c in self.coeffs]}


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of an image of ``width`` x ``height`` pixels, plus a distortion model."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: Distortion = field(default_factory=Distortion)

    def __post_init__(self):
        for name in ("width", "height"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
                raise RigError(f"{name}: must be a positive integer, got {brief(v)}")
            object.__setattr__(self, name, int(v))
        problem = image_size_problem(self.width, self.height)
        if problem:
            raise RigError(problem)
        for name in ("fx", "fy", "cx", "cy"):
            v = getattr(self, name)
            try:
                fv = float(v)
            except (TypeError, ValueError):
                raise RigError(f"{name}: must be a number, got {brief(v)}") from None
            if not np.isfinite(fv):
                raise RigError(f"{name}: must be finite, got {brief(v)}")
            object.__setattr__(self, name, fv)
        if self.fx <= 0 or self.fy <= 0:
            raise RigError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if not isinstance(self.distortion, Distortion):
            raise RigError("distortion: expected a Distortion")

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def from_K(cls, K, width: int, height: int, distortion: Distortion | None = None) -> "Intrinsics":
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3):
            raise RigError(f"K: expected a 3x3 matrix, got shape {K.shape}")
        if abs(K[0, 1]) > 1e-9 or np.abs(K[2] - [0, 0, 1]).max() > 1e-9 or abs(K[1, 0]) > 1e-9:
            raise RigError("K: expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew)")
        return cls(width, height, K[0, 0], K[1, 1], K[0, 2], K[1, 2], distortion or Distortion())

    # -- matrices -----------------------------------------------------------------------------
    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def K_inv(self) -> np.ndarray:
        return np.array(
            [[1 / self.fx, 0.0, -self.cx / self.fx], [0.0, 1 / self.fy, -self.cy / self.fy], [0.0, 0.0, 1.0]]
        )

    @property
    def size(self) -> tuple[int, int]:
        """``(width, height)``, as OpenCV takes image sizes."""
        return (self.width, self.height)

    @property
    def shape(self) -> tuple[int, int]:
        """``(height, width)``, as numpy image arrays have it."""
        return (self.height, self.width)

    def pinhole(self) -> "Intrinsics":
        """The same camera without distortion (what images are after :meth:`undistort_maps`)."""
        return Intrinsics(self.width, self.height, self.fx, self.fy, self.cx, self.cy)

    def scaled(self, factor: float) -> "Intrinsics":
        """Intrinsics of the image resized by ``factor`` (pixel centres kept: c' = (c + 0.5) f - 0.5).

        Only for pinhole intrinsics; used for image pyramids (factor 0.5 per level).
        """
        if not self.distortion.is_identity:
            raise RigError("scaled(): undistort first; distorted intrinsics do not scale exactly")
        w = max(1, int(round(self.width * factor)))
        h = max(1, int(round(self.height * factor)))
        return Intrinsics(
            w, h, self.fx * factor, self.fy * factor, (self.cx + 0.5) * factor - 0.5, (self.cy + 0.5) * factor - 0.5
        )

    # -- projection ---------------------------------------------------------------------------
    def project(self, points: np.ndarray) -> np.ndarray:
        """Pixels ``(..., 2)`` of camera-frame points ``(..., 3)`` (z > 0 expected), with distortion."""
        p = np.asarray(points, dtype=np.float64)
        z = p[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = p[..., :2] / z[..., None]
        xy = self.distortion.distort(xy)
        return np.stack([xy[..., 0] * self.fx + self.cx, xy[..., 1] * self.fy + self.cy], axis=-1)

    def unproject(self, pixels: np.ndarray) -> np.ndarray:
        """Rays ``(..., 3)`` with z = 1 through pixels ``(..., 2)``, distortion removed."""
        uv = np.asarray(pixels, dtype=np.float64)
        xy = np.stack([(uv[..., 0] - self.cx) / self.fx, (uv[..., 1] - self.cy) / self.fy], axis=-1)
        xy = self.distortion.undistort(xy)
        return np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)

    def backproject_depth(self, depth_m: np.ndarray) -> np.ndarray:
        """Camera-frame points ``(H, W, 3)`` of a depth image in metres (0 stays at the origin)."""
        depth_m = np.asarray(depth_m)
        if depth_m.shape != self.shape:
            raise RigError(f"depth image is {depth_m.shape[1]}x{depth_m.shape[0]}, camera is {self.width}x{self.height}")
        v, u = np.mgrid[0 : self.height, 0 : self.width]
        rays = self.unproject(np.stack([u, v], axis=-1).astype(np.float64))
        return rays * depth_m[..., None]

    def undistort_maps(self) -> tuple[np.ndarray, np.ndarray]:
        """``(map_x, map_y)`` float32 ``(H, W)`` for ``cv2.remap`` into the pinhole image.

        Pixel (u, v) of the output (intrinsics :meth:`pinhole`) samples the input at
        ``project(unproject_pinhole(u, v))``. Identity maps when there is no distortion.
        """
        v, u = np.mgrid[0 : self.height, 0 : self.width].astype(np.float64)
        xy = np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy], axis=-1)
        xy = self.distortion.distort(xy)
        map_x = (xy[..., 0] * self.fx + self.cx).astype(np.float32)
        map_y = (xy[..., 1] * self.fy + self.cy).astype(np.float32)
        return map_x, map_y

    # -- serialisation ------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "distortion": self.distortion.to_dict(),
        }

    def __repr__(self) -> str:
        d = "" if self.distortion.model == "none" else f", {self.distortion.model}"
        return (
            f"Intrinsics({self.width}x{self.height}, fx={self.fx:.3f}, fy={self.fy:.3f}, "
            f"cx={self.cx:.3f}, cy={self.cy:.3f}{d})"
        )
