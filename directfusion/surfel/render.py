"""The one renderer of surfel maps: z-buffered disk splats into a pinhole camera, and viewpoints.

:func:`splat` draws surfels as disks of their radius, coloured by the surfels' colours (optionally
shaded by the normal), z-buffered, into a pinhole camera with the given ``K`` and image size (no
lens distortion: the map is compared with undistorted frames, as tracking and fusion use them).
Back-facing surfels are culled, so a room seen from outside shows its inside (its walls face
inwards). The z-buffer, the images and the crack filling are compiled kernels
(:mod:`directfusion.jit`): one pass over the surfels and their pixels, no temporaries. The pinholes and cracks left between the disks of one surface are then filled in screen space
(:func:`fill_gaps`, bounded by depth discontinuities), as point-based renderers do.

Users reach it through ``directfusion render`` (:func:`render_cloud`, poses from :func:`parse_pose`)
and through the previews ``fuse`` and ``reconstruct`` write (:func:`render_previews`: ``preview.png``
from a camera pose of the run, ``overview.png`` from outside the scene, :func:`overview_pose`).
"""

from __future__ import annotations

import math
import re

import numpy as np

from directfusion.camera import Intrinsics
from directfusion.errors import DirectFusionError
from directfusion.geometry import as_rigid, make_T, quat_to_R
from directfusion.jit import kernel

__all__ = [
    "splat",
    "fill_gaps",
    "render_cloud",
    "depth_units",
    "overview_pose",
    "look_at",
    "preview_intrinsics",
    "parse_pose",
    "parse_preview_pose",
    "preview_camera",
    "render_preview",
    "render_previews",
    "PoseSpecError",
    "BACKGROUND",
]


#: background of rendered colour images (dark grey, as 3-D viewers use)
BACKGROUND = (40, 40, 40)


class PoseSpecError(DirectFusionError):
    """A pose given on the command line (``--pose``, ``--preview-pose``) cannot be understood."""


def _as_cf(a: np.ndarray, n: int, name: str, dtype=np.float32) -> np.ndarray:
    """``(N, 3)`` -> component-first ``(3, N)`` with a shape check."""
    a = np.asarray(a)
    if a.shape != (n, 3):
        raise ValueError(f"{name}: expected shape ({n}, 3), got {a.shape}")
    return np.ascontiguousarray(a.T, dtype=dtype)


_EMPTY = np.iinfo(np.int64).max


@kernel
def _zbuffer(P, N, r, R, t, fx, fy, cx, cy, W, H, max_splat_px, backface_cull):
    """The z-buffer of :func:`splat`: ``(H W,)`` int64 keys (:data:`_EMPTY` where no disk falls), the
    surfel of each key's rank, and each surfel's cosine to its view ray ``(N,)`` float32 (0 for the culled).

    ``P``, ``N`` ``(3, N)`` float32 world positions and normals, ``r`` ``(N,)`` radii, ``R``, ``t``
    the float32 rotation and translation of ``T_world_cam``. A key is the depth's float32 bits
    (positive floats order as integers) above the surfel's index, so the minimum over the disks
    covering a pixel gives the nearest one and its depth. Surfel ``i`` covers the pixels whose
    centres are within its radius in pixels ``rpx`` (clamped to ``[0.5, max_splat_px]``) of its
    projected centre ``(u, v)``, and the pixel it rounds to; its depth at a pixel is where the
    pixel's ray meets the surfel's plane (oblique surfaces z-test correctly), clamped to twice
    its radius around its centre's depth. Per-surfel maths is float32 and per-pixel maths float64,
    as numpy promotes the same expressions."""
    n = r.size
    cosines = np.zeros(n, np.float32)
    fx32, fy32, cx32, cy32 = np.float32(fx), np.float32(fy), np.float32(cx), np.float32(cy)
    f32 = np.float32(0.5 * (fx + fy))
    rmax = np.float32(max_splat_px)
    # pass 1, per surfel: camera-frame centre and normal, cull, disk radius in pixels
    kept = np.empty(n, np.int64)
    cam = np.empty((n, 7), np.float32)  # x, y, z, normal (3), radius in pixels
    m = 0
    for i in range(n):
        q0, q1, q2 = P[0, i] - t[0], P[1, i] - t[1], P[2, i] - t[2]
        x = q0 * R[0, 0] + q1 * R[1, 0] + q2 * R[2, 0]
        y = q0 * R[0, 1] + q1 * R[1, 1] + q2 * R[2, 1]
        z = q0 * R[0, 2] + q1 * R[1, 2] + q2 * R[2, 2]
        if not z > 1e-3:
            continue
        m0 = N[0, i] * R[0, 0] + N[1, i] * R[1, 0] + N[2, i] * R[2, 0]
        m1 = N[0, i] * R[0, 1] + N[1, i] * R[1, 1] + N[2, i] * R[2, 1]
        m2 = N[0, i] * R[0, 2] + N[1, i] * R[1, 2] + N[2, i] * R[2, 2]
        dist = np.sqrt(x * x + y * y + z * z)
        c = -(m0 * x + m1 * y + m2 * z) / max(dist, np.float32(1e-9))
        if backface_cull and not c > 0:
            continue
        cosines[i] = c
        kept[m] = i
        cam[m, 0], cam[m, 1], cam[m, 2], cam[m, 3], cam[m, 4], cam[m, 5] = x, y, z, m0, m1, m2
        cam[m, 6] = min(max(r[i] * f32 / z, np.float32(0.5)), rmax)
        m += 1
    # largest disks first (stable): of two disks meeting a pixel at one depth, the larger wins
    rank = np.argsort(-cam[:m, 6], kind="mergesort")
    surfel = kept[:m][rank]
    # pass 2, per disk: the pixels it covers
    zbuf = np.full(H * W, _EMPTY, np.int64)
    R_max = int(math.ceil(max_splat_px))
    depth32 = np.empty(1, np.float32)
    bits = depth32.view(np.int32)  # the float32's bits as an integer
    for k in range(m):
        j = rank[k]
        x, y, z, m0, m1, m2, rpx = cam[j, 0], cam[j, 1], cam[j, 2], cam[j, 3], cam[j, 4], cam[j, 5], cam[j, 6]
        u = x / z * fx32 + cx32
        v = y / z * fy32 + cy32
        ui, vi = int(np.rint(u)), int(np.rint(v))
        ndotc = m0 * x + m1 * y + m2 * z
        zspan = r[surfel[k]] * np.float32(2.0)
        lo, hi = np.float64(z - zspan), np.float64(z + zspan)
        r2 = np.float64(rpx * rpx)
        # a pixel centre is within 0.5 px per axis of the rounded centre: farther offsets cannot be reached
        reach = min(R_max, int(math.floor(rpx + 0.5)))
        for dy in range(-reach, reach + 1):
            vv = vi + dy
            if vv < 0 or vv >= H:
                continue
            for dx in range(-reach, reach + 1):
                uu = ui + dx
                if uu < 0 or uu >= W:
                    continue
                if dx != 0 or dy != 0:
                    du = np.float64(uu) - np.float64(u)
                    dv = np.float64(vv) - np.float64(v)
                    if du * du + dv * dv > r2:
                        continue
                rx = (np.float64(uu) - np.float64(cx32)) / np.float64(fx32)
                ry = (np.float64(vv) - np.float64(cy32)) / np.float64(fy32)
                den = np.float64(m0) * rx + np.float64(m1) * ry + np.float64(m2)
                zp = np.float64(ndotc) / den if abs(den) > 1e-6 else np.float64(z)
                depth32[0] = min(max(zp, lo), hi)
                if not depth32[0] > 1e-3:
                    continue
                key = (np.int64(bits[0]) << 32) | k
                p = vv * W + uu
                if key < zbuf[p]:
                    zbuf[p] = key
    return zbuf, surfel, cosines


def splat(
    positions: np.ndarray,
    normals: np.ndarray,
    colors: np.ndarray,
    radii: np.ndarray,
    T_world_cam: np.ndarray,
    intrinsics: Intrinsics,
    *,
    background: tuple[int, int, int] = BACKGROUND,
    shading: float = 0.35,
    backface_cull: bool = True,
    max_splat_px: int = 4,
    gap_px: int = 2,
) -> tuple[np.ndarray, np.ndarray]:
    """Render surfels into a pinhole camera.

    Args:
        positions, normals: ``(N, 3)`` world frame.
        colors: ``(N, 3)`` RGB (uint8 or float 0..255).
        radii: ``(N,)`` metres.
        T_world_cam: ``(4, 4)`` pose of the rendering camera.
        intrinsics: its pinhole intrinsics (image size).
        shading: 0 = flat colours; s darkens by ``1 - s (1 - |cos|)`` with the angle to the view ray.
        max_splat_px: largest disk radius drawn, in pixels.
        gap_px: empty pixels enclosed by surface within this many pixels are filled
            (:func:`fill_gaps`; 0 = off).

    Returns ``(rgb (H, W, 3) uint8, depth (H, W) float32 metres, 0 where empty)``. Each surfel is a
    disk of its radius (at least half a pixel) in its own plane; the nearest disk wins each pixel.
    """
    n = len(np.asarray(radii).reshape(-1))
    P = _as_cf(positions, n, "positions")
    N = _as_cf(normals, n, "normals")
    C = np.asarray(colors)
    if C.shape != (n, 3):
        raise ValueError(f"colors: expected shape ({n}, 3), got {C.shape}")
    r = np.asarray(radii, np.float32).reshape(n)
    T = as_rigid(T_world_cam, "preview pose")
    R = T[:3, :3].astype(np.float32)
    t = T[:3, 3].astype(np.float32)
    H, W = intrinsics.shape
    zbuf, surfel, cos = _zbuffer(P, N, r, R, t, float(intrinsics.fx), float(intrinsics.fy), float(intrinsics.cx),
                                 float(intrinsics.cy), W, H, float(max_splat_px), bool(backface_cull))
    rgb, depth = _resolve(zbuf, surfel, C, cos, np.float32(shading), np.asarray(background, np.float32), H, W)
    if gap_px > 0:
        fill_gaps(rgb, depth, gap_px)
    return _to_uint8(rgb), depth


@kernel
def _resolve(zbuf, surfel, colors, cosines, shading, background, H, W):
    """The images of a z-buffer: ``(rgb (H, W, 3) float32, depth (H, W) float32)``, the background
    and 0 where it is empty; colours darkened by ``1 - shading (1 - |cos|)`` when shading > 0."""
    rgb = np.empty((H, W, 3), np.float32)
    depth = np.zeros((H, W), np.float32)
    bits = np.empty(1, np.int32)
    as_float = bits.view(np.float32)
    one = np.float32(1.0)
    for p in range(H * W):
        y, x = p // W, p % W
        key = zbuf[p]
        if key == _EMPTY:
            rgb[y, x, 0], rgb[y, x, 1], rgb[y, x, 2] = background[0], background[1], background[2]
            continue
        i = surfel[key & 0xFFFFFFFF]
        bits[0] = np.int32(key >> 32)
        depth[y, x] = as_float[0]
        f = one
        if shading > 0:
            f = one - shading * (one - min(max(abs(cosines[i]), np.float32(0)), one))
        for ch in range(3):
            c = np.float32(colors[i, ch])
            rgb[y, x, ch] = c * f if shading > 0 else c
    return rgb, depth


@kernel
def _to_uint8(rgb):
    """Float RGB -> uint8, rounded half to even and clamped to 0..255."""
    out = np.empty(rgb.shape, np.uint8)
    flat, src = out.reshape(-1), rgb.reshape(-1)
    for k in range(src.size):
        flat[k] = np.uint8(min(max(np.rint(src[k]), np.float32(0)), np.float32(255)))
    return out


#: the eight directions :func:`fill_gaps` looks along (dx, dy), counter-clockwise
_DIRECTIONS = ((1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1))


def fill_gaps(rgb: np.ndarray, depth: np.ndarray, gap_px: int = 2, min_lines: int = 2,
              depth_jump: float = 0.05) -> int:
    """Fill, in place, the empty pixels of a splatted view that lie inside the surface.

    Disks of eq. 18's radius just touch on a regular grid of surfel centres; a fused map's centres
    are not regular (the map spawns no surfel in a cell next to a matched one, averaging moves
    centres, the render pose is not a fused one), so pinholes and cracks a few pixels wide open
    between disks that belong to one surface. An empty pixel is filled when, on at least
    ``min_lines`` of the four lines through it (the two axes and the two diagonals), drawn pixels
    of one surface lie on both sides within ``gap_px`` pixels: it is then inside that surface's
    outline, locally. "One surface": depths within ``depth_jump`` (relative) of the nearest drawn
    pixel found, the depth discontinuity test the measurement uses for edges
    (``FusionConfig.edge_jump``), so a crack between a surface and one behind it stays open. A
    pixel outside a convex outline has surface on one side of every line through it, so
    silhouettes do not grow. Cracks up to ``gap_px`` pixels wide close, and their crossings; of
    one up to ``2 gap_px - 1`` wide the middle does; wider gaps stay open. The filled depth and
    colour are the inverse-distance weighted means of the drawn pixels found (one pass: filled
    pixels do not feed others).

    ``rgb`` ``(H, W, 3)`` float32, ``depth`` ``(H, W)`` float32 metres (0 = empty). Returns the
    number of pixels filled.
    """
    H, W = depth.shape
    if gap_px < 1:
        return 0
    return _fill_gaps(rgb, depth, int(gap_px), int(min_lines), np.float32(1 + depth_jump), np.array(_DIRECTIONS))


@kernel
def _fill_gaps(rgb, depth, g, min_lines, jump, directions):
    """:func:`fill_gaps`' work: the fills are computed from the drawn pixels only, then written.
    ``directions``: the 8 of :data:`_DIRECTIONS`, opposite ones 4 apart."""
    H, W = depth.shape
    n_dir = directions.shape[0]
    half = n_dir // 2  # direction k + half is opposite direction k
    hz = np.zeros(n_dir, np.float32)  # first drawn pixel along each direction: depth,
    hs = np.zeros(n_dir, np.int64)  # its step (0 = none within g)
    w = np.zeros(n_dir, np.float32)
    wz = np.zeros(n_dir, np.float32)
    fills = []  # (pixel, depth, r, g, b)
    for y in range(H):
        for x in range(W):
            if depth[y, x] > 0:
                continue
            zmin = np.float32(np.inf)
            for k in range(n_dir):
                hs[k] = 0
                for s in range(1, g + 1):
                    yy, xx = y + directions[k, 1] * s, x + directions[k, 0] * s
                    if yy < 0 or yy >= H or xx < 0 or xx >= W:
                        break
                    if depth[yy, xx] > 0:
                        hz[k], hs[k] = depth[yy, xx], s
                        zmin = min(zmin, hz[k])
                        break
            if zmin == np.inf:
                continue
            lines = 0
            for k in range(half):
                w[k] = w[k + half] = 0
                if (hs[k] > 0 and hs[k + half] > 0 and hz[k] <= zmin * jump and hz[k + half] <= zmin * jump):
                    lines += 1
                    a, b = np.float32(hs[k]), np.float32(hs[k + half])
                    w[k], w[k + half] = b / (a + b), a / (a + b)
            if lines < min_lines:
                continue
            # numpy's order for a sum of 8 (its pairwise summation), so the kernel and a plain-numpy
            # version of it agree to the bit
            for k in range(n_dir):
                wz[k] = w[k] * hz[k]
            wsum = ((w[0] + w[1]) + (w[2] + w[3])) + ((w[4] + w[5]) + (w[6] + w[7]))
            zsum = ((wz[0] + wz[1]) + (wz[2] + wz[3])) + ((wz[4] + wz[5]) + (wz[6] + wz[7]))
            c0 = c1 = c2 = np.float32(0)
            for k in range(n_dir):
                if w[k] != 0:
                    sy, sx = y + directions[k, 1] * hs[k], x + directions[k, 0] * hs[k]
                    c0 += w[k] * rgb[sy, sx, 0]
                    c1 += w[k] * rgb[sy, sx, 1]
                    c2 += w[k] * rgb[sy, sx, 2]
            fills.append((y * W + x, zsum / wsum, c0 / wsum, c1 / wsum, c2 / wsum))
    for p, z, c0, c1, c2 in fills:
        y, x = p // W, p % W
        depth[y, x] = z
        rgb[y, x, 0], rgb[y, x, 1], rgb[y, x, 2] = c0, c1, c2
    return len(fills)


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """``T_world_cam`` of a camera at ``eye`` looking at ``target`` with image-up along ``up``."""
    eye, target, up = (np.asarray(a, np.float64) for a in (eye, target, up))
    zc = target - eye
    zc /= np.linalg.norm(zc)
    yc = -up - np.dot(-up, zc) * zc
    if np.linalg.norm(yc) < 1e-9:  # looking along up: any perpendicular
        yc = np.cross(zc, [1.0, 0.0, 0.0] if abs(zc[0]) < 0.9 else [0.0, 1.0, 0.0])
    yc /= np.linalg.norm(yc)
    xc = np.cross(yc, zc)
    return make_T(np.stack([xc, yc, zc], axis=1), eye)


def preview_intrinsics(width: int = 640, height: int = 480, hfov_deg: float = 70.0) -> Intrinsics:
    """A pinhole camera of the given size and horizontal field of view (for overview renders)."""
    f = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
    return Intrinsics(width, height, f, f, (width - 1) / 2, (height - 1) / 2)


def overview_pose(positions: np.ndarray, cam_poses: np.ndarray, intrinsics: Intrinsics,
                  elevation_deg: float = 40.0, keep: float = 97.0) -> np.ndarray:
    """A viewpoint above and behind the cameras, looking down at the map, framing it.

    ``positions`` ``(N, 3)`` surfel centres; ``cam_poses`` ``(K, 4, 4)`` the trajectory (its image
    up direction gives "up", its mean viewing direction the heading). The camera looks down by
    ``elevation_deg`` and backs off until ``keep`` percent of the surfels are inside the image,
    re-centred on them.
    """
    P = np.asarray(positions, np.float64).reshape(-1, 3)
    Ts = np.asarray(cam_poses, np.float64).reshape(-1, 4, 4)
    if not len(P) or not len(Ts):
        raise ValueError("overview_pose needs surfels and camera poses")
    if len(P) > 50000:
        P = P[np.random.default_rng(0).choice(len(P), 50000, replace=False)]
    up = -Ts[:, :3, 1].mean(axis=0)
    up /= max(np.linalg.norm(up), 1e-12)
    fwd = Ts[:, :3, 2].mean(axis=0)
    fwd_h = fwd - np.dot(fwd, up) * up
    if np.linalg.norm(fwd_h) < 0.2:  # cameras look all around (a loop in a room): use the first view
        fwd = Ts[0, :3, 2]
        fwd_h = fwd - np.dot(fwd, up) * up
        if np.linalg.norm(fwd_h) < 1e-6:
            fwd_h = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    fwd_h /= np.linalg.norm(fwd_h)
    el = math.radians(elevation_deg)
    d = fwd_h * math.cos(el) - up * math.sin(el)  # viewing direction
    tx = intrinsics.width / (2 * intrinsics.fx)
    ty = intrinsics.height / (2 * intrinsics.fy)
    centre = np.median(P, axis=0)
    T = look_at(centre - d, centre, up)
    for _ in range(3):
        x_ax, y_ax = T[:3, 0], T[:3, 1]
        q = P - centre
        a = q @ d
        # distance behind the centre at which a point's offsets fit the half fields of view
        need = np.maximum(np.abs(q @ x_ax) / tx, np.abs(q @ y_ax) / ty) - a
        dist = max(float(np.percentile(need, keep)), 1e-3)
        T = look_at(centre - d * dist, centre, up)
        # re-centre on the surfels' image bounding box
        pc = (P - T[:3, 3]) @ T[:3, :3]
        front = pc[:, 2] > 1e-3
        if front.sum() < 10:
            break
        xs, ys = pc[front, 0] / pc[front, 2], pc[front, 1] / pc[front, 2]
        lo, hi = (100 - keep) / 2, 100 - (100 - keep) / 2
        cx = 0.5 * (np.percentile(xs, lo) + np.percentile(xs, hi))
        cy = 0.5 * (np.percentile(ys, lo) + np.percentile(ys, hi))
        centre = centre + dist * (cx * x_ax + cy * y_ax)
    return T


_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"


def parse_pose(spec: str, option: str = "--pose") -> np.ndarray | None:
    """``"tx ty tz qx qy qz qw"`` (TUM order, spaces or commas; ``T_world_cam``) -> ``(4, 4)``.

    Returns None when ``spec`` is not seven numbers; raises :class:`PoseSpecError` (naming
    ``option``) for non-finite values or a quaternion that is not of unit norm (within 1e-3, the
    tolerance of trajectory files).
    """
    parts = [p for p in re.split(r"[,\s]+", spec.strip()) if p]
    if len(parts) != 7 or not all(re.fullmatch(_NUM, p) for p in parts):
        return None
    vals = np.array([float(p) for p in parts])
    if not np.all(np.isfinite(vals)) or np.abs(vals).max() > 1e6:
        raise PoseSpecError(f"{option} {spec!r}: values must be finite (metres, unit quaternion)")
    q = vals[3:]
    nq = float(np.linalg.norm(q))
    if abs(nq - 1) > 1e-3:
        raise PoseSpecError(f"{option} {spec!r}: quaternion norm {nq:.6g} is not 1")
    return make_T(quat_to_R(q / nq), vals[:3])


def parse_preview_pose(spec: str) -> tuple[str, object]:
    """Read ``--preview-pose``: ``overview``, ``first``, ``last``, ``frame:N`` or a TUM pose
    ``tx,ty,tz,qx,qy,qz,qw`` (commas or spaces). Returns ``(kind, value)``."""
    s = spec.strip().lower()
    if s in ("overview", "first", "last"):
        return s, None
    m = re.fullmatch(r"frame[:=](\d+)", s)
    if m:
        return "frame", int(m.group(1))
    T = parse_pose(s, "--preview-pose")
    if T is not None:
        return "pose", T
    raise PoseSpecError(
        f"--preview-pose {spec!r}: expected overview, first, last, frame:N or 'tx,ty,tz,qx,qy,qz,qw'"
    )


def preview_camera(result, spec: str = "overview") -> tuple[np.ndarray, Intrinsics, str]:
    """The pose, camera and a description of the preview view ``spec`` for a fusion result.

    ``result`` is a :class:`directfusion.surfel.FusionResult`. ``first``/``last``/``frame:N`` use a
    fused frame's pose and the capture's camera; ``overview`` a wider camera above the trajectory.
    """
    kind, value = parse_preview_pose(spec)
    intr = result.intrinsics
    fused = sorted(result.poses)
    if kind == "pose":
        return value, intr, "given pose"
    if kind in ("first", "last"):
        i = fused[0] if kind == "first" else fused[-1]
        return result.poses[i], intr, f"frame {i} ({kind})"
    if kind == "frame":
        if value not in result.poses:
            near = min(fused, key=lambda i: abs(i - value))
            raise PoseSpecError(f"--preview-pose frame:{value}: that frame was not fused (nearest fused frame: {near})")
        return result.poses[value], intr, f"frame {value}"
    cam = preview_intrinsics(intr.width, intr.height)
    if len(result.cloud) == 0:
        return result.poses[fused[0]], intr, f"frame {fused[0]} (empty map)"
    Ts = np.stack([result.poses[i] for i in fused])
    return overview_pose(result.cloud.positions, Ts, cam), cam, "overview"


def render_preview(result, spec: str = "overview", **kw) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """Splat ``result.cloud`` from the view ``spec``; returns ``(rgb, depth, T_world_cam, description)``."""
    T, intr, what = preview_camera(result, spec)
    c = result.cloud
    rgb, depth = splat(c.positions, c.normals, c.colors, c.radii, T, intr, **kw)
    return rgb, depth, T, what


def render_cloud(cloud, T_world_cam: np.ndarray, intrinsics: Intrinsics, **kw) -> tuple[np.ndarray, np.ndarray]:
    """Splat a :class:`~directfusion.io.ply.SurfelCloud` (see :func:`splat`; flat colours unless
    ``shading`` is given): ``(rgb (H, W, 3) uint8, depth (H, W) float32 metres, 0 = nothing)``."""
    kw.setdefault("shading", 0.0)
    return splat(cloud.positions, cloud.normals, cloud.colors, cloud.radii, T_world_cam, intrinsics.pinhole(), **kw)


def depth_units(depth_m: np.ndarray, depth_scale: float) -> np.ndarray:
    """Metres ``(H, W)`` -> uint16 units of ``depth_scale`` metres (0 stays 0; beyond the range of
    uint16 becomes 0, "no measurement", rather than a wrong clipped depth)."""
    u = np.rint(np.asarray(depth_m, np.float64) / depth_scale)
    u[~np.isfinite(u) | (u < 0) | (u > np.iinfo(np.uint16).max)] = 0
    return u.astype(np.uint16)


def render_previews(result, spec: str = "first") -> tuple[dict, dict]:
    """The two views ``fuse`` and ``reconstruct`` write of a fusion result: ``preview`` (the view
    ``spec`` of :func:`preview_camera`, flat colours) and ``overview`` (from outside the scene,
    shaded by the normals so that its shape reads). Returns ``(images, entries)``: the RGB images
    by name, and their stats sections, each with the view's description, the spec and ``T_world_cam``.
    """
    images, entries = {}, {}
    for name, view, shading in (("preview", spec, 0.0), ("overview", "overview", 0.35)):
        images[name], _, T, what = render_preview(result, view, shading=shading)
        entries[name] = {"view": what, "spec": view, "T_world_cam": T.tolist()}
    return images, entries
