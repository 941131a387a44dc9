"""Per-frame preparation for tracking: intensity, undistortion, pyramid, metric depth.

A frame of a distorted camera (TUM fr1) is *not* resampled as a whole unless it becomes a
keyframe. What every frame needs is cheap:

* the coarse levels (1 and up) of the undistorted intensity pyramid: the recorded grey image is
  halved (2x2 means) and resampled once at level 1 through the lens (a 320x240 remap, a quarter
  of the full one), then halved again;
* level 0 and the depth are sampled *through the lens* where the solver needs them: the pinhole
  pixels of the warped points are mapped to the recorded image by bilinear lookups in the
  undistortion maps (:class:`Lens`, 1.4e-4 px RMS from the exact model) and the recorded image is
  sampled there. One bilinear interpolation of the recorded pixels, as the reference's own
  intensities (the undistorted keyframe image samples the same recorded pixels at the same kind
  of positions), instead of two.

The full undistorted level 0 and depth (:attr:`PreparedFrame.pyramid`) are made on first use:
relocalisation and users of the pyramid; keyframes read their level-0 pixels through the lens as
well (:class:`LensView`) and resample only the depth, and local mapping aligns against a keyframe's
level 0 through the lens too (:meth:`PreparedFrame.backend_pyramid`): a frame's grey image is never
undistorted whole unless someone asks for it. Pixels of the pinhole image that see no recorded pixel (the corners of a
barrel-undistorted image) are NaN, never black: they are neither selected nor matched.

Cameras without distortion use the recorded images directly.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from directfusion.camera import Intrinsics
from directfusion.errors import TrackingError
from directfusion.jit import kernel
from directfusion.slam.pyramid import ImagePyramid, intensity_pyramid, pyramid_intrinsics

__all__ = ["Lens", "DistortedImage", "LensView", "PreparedFrame", "FramePreparer"]

_NAN = float("nan")


class Lens:
    """Pinhole pixel -> recorded (distorted) pixel of one camera, for points.

    ``(u, v)`` ``(1, N)`` float32 pinhole pixels give ``(ud, vd)`` ``(1, N)`` in the recorded image:
    bilinear lookups in the undistortion maps (exact at pixel centres, 1.4e-4 px RMS between them
    on TUM fr1's strong distortion); NaN outside the pinhole image.
    """

    def __init__(self, map_x: np.ndarray, map_y: np.ndarray):
        self.map_x = np.ascontiguousarray(map_x, dtype=np.float32)
        self.map_y = np.ascontiguousarray(map_y, dtype=np.float32)

    def __call__(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ud = cv2.remap(self.map_x, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=_NAN)
        vd = cv2.remap(self.map_y, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=_NAN)
        return ud, vd


@dataclass
class DistortedImage:
    """A recorded level-0 image (intensity or depth, float32, NaN = invalid) and its lens.

    :meth:`sample` returns the bilinear samples ``(N,)`` at pinhole pixels ``(1, N)`` (NaN outside);
    the solver (:func:`directfusion.slam.align.align`) takes it wherever it takes a pinhole level-0
    image.
    """

    image: np.ndarray
    lens: Lens

    def sample(self, u: np.ndarray, v: np.ndarray, lens_uv: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        ud, vd = lens_uv if lens_uv is not None else self.lens(u, v)
        return cv2.remap(self.image, ud, vd, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=_NAN)[0]


class LensView:
    """The pinhole level 0 of a recorded image, read at integer pixels through the lens.

    ``view[v, u]`` (integer index arrays) equals ``undistort(image)[v, u]``: the undistortion
    maps' recorded positions of those pixels, sampled bilinearly. Keyframe building reads a few
    thousand level-0 pixels (:func:`directfusion.slam.keyframe.refine_children`) and never needs
    the whole resampled image; :meth:`full` makes it when it does.
    """

    def __init__(self, image: np.ndarray, map_x: np.ndarray, map_y: np.ndarray, map_xy: np.ndarray | None = None):
        self.image, self.map_x, self.map_y = image, map_x, map_y
        # both maps interleaved ``(H * W, 2)``: one gather gives the two-channel map remap takes
        self.map_xy = map_xy if map_xy is not None else np.stack([map_x, map_y], -1).reshape(-1, 2)

    @property
    def shape(self) -> tuple[int, int]:
        return self.map_x.shape

    def __getitem__(self, key) -> np.ndarray:
        v, u = key
        v, u = np.asarray(v), np.asarray(u)
        shape = np.broadcast(v, u).shape
        idx = (v * self.map_x.shape[1] + u).reshape(-1)
        uv = np.take(self.map_xy, idx, axis=0).reshape(1, -1, 2)
        out = cv2.remap(self.image, uv, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=_NAN)
        return out.reshape(shape)

    def full(self) -> np.ndarray:
        return cv2.remap(self.image, self.map_x, self.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=_NAN)


@dataclass
class PreparedFrame:
    """A frame ready for the tracker.

    Attributes:
        images: per-level intensities the solver samples: level 0 is the pinhole image, or a
            :class:`DistortedImage` when the camera is distorted (no full undistortion per frame).
        depth: level-0 depth in metres (NaN = invalid), pinhole or :class:`DistortedImage`.
        depth_valid_share: share of the recorded pixels with valid depth.
        intrinsics: pinhole intrinsics per level.
    """

    images: list
    depth: "np.ndarray | DistortedImage"
    depth_valid_share: float
    intrinsics: list[Intrinsics]
    _preparer: "FramePreparer | None" = field(default=None, repr=False)
    _pyramid: ImagePyramid | None = field(default=None, repr=False)
    _depth0: np.ndarray | None = field(default=None, repr=False)
    _raw8: np.ndarray | None = field(default=None, repr=False)

    @property
    def pyramid(self) -> ImagePyramid:
        """The undistorted pyramid (level 0 and depth resampled on first use, then kept)."""
        if self._pyramid is None:
            g0, d0 = self.images[0], self.depth
            if isinstance(g0, DistortedImage):
                g0 = self._preparer.undistort(g0.image, linear=True)
            if isinstance(d0, DistortedImage):
                d0 = self._undistorted_depth()
            self._pyramid = ImagePyramid([g0] + list(self.images[1:]), d0, self.intrinsics)
        return self._pyramid

    @property
    def distorted(self) -> bool:
        return isinstance(self.images[0], DistortedImage)

    def keyframe_pyramid(self) -> ImagePyramid:
        """What keyframe building reads: the pyramid with the undistorted depth, and level 0 as a
        :class:`LensView` unless the undistorted image exists already (it reads few pixels)."""
        if self._pyramid is not None or not self.distorted:
            return self.pyramid
        d0 = self._undistorted_depth() if isinstance(self.depth, DistortedImage) else self.depth
        prep = self._preparer
        view = LensView(self.images[0].image, prep._mx, prep._my, prep._mxy)
        return ImagePyramid([view] + list(self.images[1:]), d0, self.intrinsics)

    def backend_pyramid(self) -> ImagePyramid:
        """What local mapping and loop closing align against when this frame is a keyframe: the
        undistorted depth the keyframe keeps, and level 0 as a :class:`DistortedImage` (sampled
        through the lens, as tracking samples every frame) unless the undistorted image exists
        already: a keyframe's grey image is not resampled whole just to be handed on."""
        if self._pyramid is not None or not self.distorted:
            return self.pyramid
        d0 = self._undistorted_depth() if isinstance(self.depth, DistortedImage) else self.depth
        return ImagePyramid(list(self.images), d0, self.intrinsics)

    def _undistorted_depth(self) -> np.ndarray:
        if self._depth0 is None:
            self._depth0 = self._preparer.undistort(self.depth.image, linear=False)
        return self._depth0

    def gray8_loader(self):
        """A function that makes :meth:`gray8` later, keeping only the recorded uint8 image."""
        if not self.distorted:
            g8 = self.gray8()
            return lambda: g8
        raw8 = self._raw8 if self._raw8 is not None else cv2.convertScaleAbs(self.images[0].image, alpha=255.0)
        mx, my = self._preparer._mx, self._preparer._my
        return lambda: cv2.remap(raw8, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def gray8(self) -> np.ndarray:
        """The undistorted level-0 intensities as ``(H, W)`` uint8 (for ORB features; 0 where unseen)."""
        g = self.pyramid.gray[0]
        if self.distorted:
            g = cv2.patchNaNs(g.copy(), 0.0)  # convertScaleAbs would make NaN white
        return cv2.convertScaleAbs(g, alpha=255.0)


class FramePreparer:
    """Turns raw frames of one (registered) camera into :class:`PreparedFrame` objects.

    Args:
        intrinsics: the colour camera as recorded (distortion included); depth must lie on the
            same pixel grid (a registered capture).
        levels: pyramid levels.
        method: pyramid implementation (see :mod:`directfusion.slam.pyramid`), used for the
            levels below the first resampled one.
        min_depth, max_depth: depths outside this range (metres) are treated as invalid.
    """

    def __init__(self, intrinsics: Intrinsics, levels: int, method: str = "opencv", min_depth: float = 0.1, max_depth: float = 10.0):
        self.source = intrinsics
        self.intrinsics = intrinsics.pinhole()
        self.levels = pyramid_intrinsics(self.intrinsics, levels)
        self.method = method
        self.min_depth, self.max_depth = float(min_depth), float(max_depth)
        self.identity = intrinsics.distortion.is_identity
        self._ranges: dict[float, tuple[int, int]] = {}
        if not self.identity:
            self._mx, self._my = intrinsics.undistort_maps()
            # nearest recorded pixel of each pinhole pixel as a flat index, -1 where none (depth)
            nx, ny = np.rint(self._mx), np.rint(self._my)
            with np.errstate(invalid="ignore"):
                seen = (nx >= 0) & (nx < intrinsics.width) & (ny >= 0) & (ny < intrinsics.height)
            self._nearest = np.where(seen, np.nan_to_num(ny) * intrinsics.width + np.nan_to_num(nx), -1).astype(np.int64).reshape(-1)
            self._mxy = np.stack([self._mx, self._my], -1).reshape(-1, 2)  # read-only, shared by every LensView
            self.lens = Lens(self._mx, self._my)
            if levels > 1:
                # level-1 pinhole pixel (u1, v1) is centred on level-0 pixel (2 u1 + 0.5, 2 v1 + 0.5);
                # its recorded position, in the halved recorded image: (x + 0.5) / 2 - 0.5
                k1 = self.levels[1]
                v1, u1 = np.mgrid[0 : k1.height, 0 : k1.width].astype(np.float64)
                xy = np.stack([(2 * u1 + 0.5 - intrinsics.cx) / intrinsics.fx, (2 * v1 + 0.5 - intrinsics.cy) / intrinsics.fy], -1)
                xy = intrinsics.distortion.distort(xy)
                self._m1x = ((xy[..., 0] * intrinsics.fx + intrinsics.cx + 0.5) * 0.5 - 0.5).astype(np.float32)
                self._m1y = ((xy[..., 1] * intrinsics.fy + intrinsics.cy + 0.5) * 0.5 - 0.5).astype(np.float32)

    # -- whole images ------------------------------------------------------------------------
    def gray_raw(self, color: np.ndarray) -> np.ndarray:
        """``(H, W, 3)`` uint8 RGB (or ``(H, W)`` grey) -> recorded ``(H, W)`` float32 in [0, 1] (not undistorted)."""
        return self._gray_raw(color)[0]

    def _gray_raw(self, color: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """:meth:`gray_raw` and the recorded uint8 grey image it was converted from, when this made
        it (else None): a keyframe's uint8 image for ORB is that one, not the float image scaled back."""
        if color.ndim == 3:
            if color.shape[2] != 3:
                raise TrackingError(f"expected an RGB image, got {color.shape[2]} channels")
            g8 = cv2.cvtColor(color, cv2.COLOR_RGB2GRAY)
        elif color.ndim == 2:
            g8 = color
        else:
            raise TrackingError(f"expected an (H, W, 3) colour image, got shape {color.shape}")
        if g8.dtype == np.uint8:
            # one pass, no uint8 -> float temporary; only an image made here is handed on (the
            # caller's own buffer may be reused for its next frame)
            return np.multiply(g8, np.float32(1 / 255.0), dtype=np.float32), (g8 if g8 is not color else None)
        return g8.astype(np.float32), None

    def depth_raw(self, depth: np.ndarray, depth_scale: float) -> np.ndarray:
        """Raw depth (units of ``depth_scale``) -> recorded float32 metres, **NaN = invalid**.

        Zero and out-of-range depths become NaN, so that bilinear samples, area averages and
        comparisons touching a hole are invalid without a separate mask.
        """
        if depth.dtype == np.uint16:
            return self._depth_raw_u16(depth, depth_scale)[0]
        z = depth.astype(np.float32) * np.float32(depth_scale)
        with np.errstate(invalid="ignore"):
            z[~((z >= self.min_depth) & (z <= self.max_depth))] = np.nan
        return z

    def _depth_raw_u16(self, depth: np.ndarray, depth_scale: float) -> tuple[np.ndarray, int]:
        """:meth:`depth_raw` of uint16 depth and the number of valid pixels: one pass
        (:func:`_metres_u16`) over the raw values in range (``[lo, hi]``, the raw values whose
        metres ``raw * scale`` lie in ``[min_depth, max_depth]``)."""
        rng = self._ranges.get(depth_scale)
        if rng is None:
            metres = np.arange(65536, dtype=np.float64) * depth_scale
            ok = np.flatnonzero((metres >= self.min_depth) & (metres <= self.max_depth))  # contiguous: raw * scale is monotone
            rng = self._ranges.setdefault(depth_scale, (int(ok[0]), int(ok[-1])) if len(ok) else (1, 0))
        lo, hi = rng
        z = np.empty(depth.shape, np.float32)
        valid = _metres_u16(np.ascontiguousarray(depth).reshape(-1), float(depth_scale), lo, hi, z.reshape(-1))
        return z, valid

    def undistort(self, image: np.ndarray, linear: bool = True) -> np.ndarray:
        """Resample a recorded float32 image into the pinhole camera (bilinear, or nearest for
        depth: a gather at precomputed indices, :func:`_gather`); NaN where the pinhole pixel sees
        no recorded pixel."""
        if self.identity:
            return image
        if linear:
            return cv2.remap(image, self._mx, self._my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=_NAN)
        out = np.empty(image.shape, np.float32)
        _gather(np.ascontiguousarray(image, dtype=np.float32).reshape(-1), self._nearest, out.reshape(-1))
        return out

    def gray(self, color: np.ndarray) -> np.ndarray:
        """Undistorted ``(H, W)`` float32 intensities in [0, 1] (NaN where no recorded pixel is seen)."""
        return self.undistort(self.gray_raw(color), linear=True)

    def depth(self, depth: np.ndarray, depth_scale: float) -> np.ndarray:
        """Undistorted float32 metres, NaN = invalid (nearest neighbour through the maps)."""
        return self.undistort(self.depth_raw(depth, depth_scale), linear=False)

    # -- per frame ---------------------------------------------------------------------------
    def __call__(self, color: np.ndarray, depth: np.ndarray, depth_scale: float) -> PreparedFrame:
        k = self.intrinsics
        if color.shape[:2] != k.shape:
            raise TrackingError(f"colour image is {color.shape[1]}x{color.shape[0]}, camera is {k.width}x{k.height}")
        if depth.shape[:2] != k.shape:
            raise TrackingError(
                f"depth image is {depth.shape[1]}x{depth.shape[0]}, colour camera is {k.width}x{k.height}; "
                "is the capture registered? run `directfusion align` first"
            )
        g, g8 = self._gray_raw(color)
        n_levels = len(self.levels)
        if depth.dtype == np.uint16:
            z, valid = self._depth_raw_u16(depth, depth_scale)
        else:
            z = self.depth_raw(depth, depth_scale)
            valid = z.size - int(np.count_nonzero(np.isnan(z)))
        share = float(valid) / z.size
        if self.identity or n_levels == 1:
            if not self.identity:
                g, z = self.undistort(g, True), self.undistort(z, False)
            pyr = ImagePyramid.build(g, z, self.levels, self.method)
            return PreparedFrame(list(pyr.gray), z, share, self.levels, self, pyr)
        h, w = g.shape
        half = cv2.resize(g[: h // 2 * 2, : w // 2 * 2], (w // 2, h // 2), interpolation=cv2.INTER_AREA)
        g1 = cv2.remap(half, self._m1x, self._m1y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=_NAN)
        images = [DistortedImage(g, self.lens)] + intensity_pyramid(g1, n_levels - 1, self.method)
        return PreparedFrame(images, DistortedImage(z, self.lens), share, self.levels, self, _raw8=g8)


@kernel
def _metres_u16(raw, scale, lo, hi, out):
    """``out = float32(raw * scale)`` where ``lo <= raw <= hi``, NaN elsewhere (all ``(N,)``);
    returns the number of valid values. ``raw * scale`` in float64, rounded once."""
    valid = 0
    for i in range(raw.size):
        d = raw[i]
        if lo <= d <= hi:
            out[i] = np.float32(d * scale)
            valid += 1
        else:
            out[i] = np.nan
    return valid


@kernel
def _gather(src, index, out):
    """``out[i] = src[index[i]]``, NaN where ``index[i] < 0`` (all flat)."""
    for i in range(index.size):
        j = index[i]
        out[i] = src[j] if j >= 0 else np.nan
