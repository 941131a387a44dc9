"""The one renderer of surfel maps: z-buffered disk splats into a pinhole camera, and viewpoints.

:func:`splat` draws surfels as disks of their radius, coloured by the surfels' colours (optionally
shaded by the normal), z-buffered, into a pinhole camera with the given ``K`` and image size (no
lens distortion: the map is compared with undistorted frames, as tracking and fusion use them).
Back-facing surfels are culled, so a room seen from outside shows its inside (its walls face
inwards). It loops over the few pixel offsets of the largest disk, never over surfels or pixels.
The pinholes and cracks left between the disks of one surface are then filled in screen space
(:func:`fill_gaps`, bounded by depth discontinuities), as point-based renderers do.

Users reach it through ``directfusion render`` (:func:`render_cloud`, poses from :func:`parse_pose`)
and through the previews ``fuse`` and ``reconstruct`` write (:func:`render_previews`: ``preview.png``
from a camera pose of the run, ``overview.png`` from outside the scene, :func:`overview_pose`).
"""

from __future__ import annotations

import math
import re

import cv2
import numpy as np

from directfusion.camera import Intrinsics
from directfusion.errors import DirectFusionError
from directfusion.geometry import as_rigid, make_T, quat_to_R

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
    q = P - t[:, None]
    pc = [q[0] * R[0, k] + q[1] * R[1, k] + q[2] * R[2, k] for k in range(3)]
    nc = [N[0] * R[0, k] + N[1] * R[1, k] + N[2] * R[2, k] for k in range(3)]
    z = pc[2]
    keep = z > 1e-3
    dist = np.sqrt(pc[0] ** 2 + pc[1] ** 2 + z**2)
    cos = -(nc[0] * pc[0] + nc[1] * pc[1] + nc[2] * z) / np.maximum(dist, 1e-9)
    if backface_cull:
        keep &= cos > 0
    idx = np.flatnonzero(keep)
    zk = z[idx]
    f = 0.5 * (intrinsics.fx + intrinsics.fy)
    rpx = np.clip(r[idx] * np.float32(f) / zk, 0.5, max_splat_px)
    # largest disks first: the surfels that can reach a pixel offset are then a prefix of the list
    order = np.argsort(-rpx, kind="stable")
    idx, zk, rpx = idx[order], zk[order], rpx[order]
    u = pc[0][idx] / zk * np.float32(intrinsics.fx) + np.float32(intrinsics.cx)
    v = pc[1][idx] / zk * np.float32(intrinsics.fy) + np.float32(intrinsics.cy)
    ui = np.rint(u).astype(np.int64)
    vi = np.rint(v).astype(np.int64)
    # each disk lies in its surfel's plane: depth at a covered pixel is where that pixel's ray meets
    # the plane (clamped to the disk's extent), so oblique surfaces z-test correctly
    nck = [nc[k][idx] for k in range(3)]
    ndotc = nck[0] * pc[0][idx] + nck[1] * pc[1][idx] + nck[2] * zk
    zspan = r[idx] * np.float32(2.0)
    ar = np.arange(len(idx), dtype=np.int64)
    # z-buffer of keys: the depth's float32 bits (positive floats order as integers) above the
    # surfel's position in the list, so one minimum gives the nearest disk and its depth
    zbuf = np.full(H * W, np.iinfo(np.int64).max, np.int64)
    neg_rpx = -rpx
    R_max = int(math.ceil(max_splat_px))
    for dy in range(-R_max, R_max + 1):
        for dx in range(-R_max, R_max + 1):
            # the pixel centre is at most 0.5 px per axis from the disk centre's rounded pixel
            reach = math.hypot(max(abs(dx) - 0.5, 0.0), max(abs(dy) - 0.5, 0.0))
            m = int(np.searchsorted(neg_rpx, -reach, side="right"))
            if m == 0:
                continue
            uu, vv = ui[:m] + dx, vi[:m] + dy
            if dx or dy:
                cover = (uu - u[:m]) ** 2 + (vv - v[:m]) ** 2 <= rpx[:m] ** 2
            else:
                cover = np.ones(m, bool)
            cover &= (uu >= 0) & (uu < W) & (vv >= 0) & (vv < H)
            s = np.flatnonzero(cover)
            if not len(s):
                continue
            rx = (uu[s] - np.float32(intrinsics.cx)) / np.float32(intrinsics.fx)
            ry = (vv[s] - np.float32(intrinsics.cy)) / np.float32(intrinsics.fy)
            den = nck[0][s] * rx + nck[1][s] * ry + nck[2][s]
            with np.errstate(divide="ignore", invalid="ignore"):
                zp = np.where(np.abs(den) > 1e-6, ndotc[s] / den, zk[s])
            zp = np.clip(zp, zk[s] - zspan[s], zk[s] + zspan[s]).astype(np.float32)
            ok = zp > 1e-3
            s, zp = s[ok], zp[ok]
            key = (zp.view(np.int32).astype(np.int64) << 32) | ar[s]
            np.minimum.at(zbuf, vv[s] * W + uu[s], key)
    hit = zbuf != np.iinfo(np.int64).max
    win = (zbuf[hit] & 0xFFFFFFFF).astype(np.int64)
    src = idx[win]
    rgb = np.empty((H * W, 3), np.float32)
    rgb[:] = np.asarray(background, np.float32)
    col = C[src].astype(np.float32)
    if shading > 0:
        col *= (1.0 - shading * (1.0 - np.clip(np.abs(cos[src]), 0, 1)))[:, None]
    rgb[hit] = col
    depth = np.zeros(H * W, np.float32)
    depth[hit] = (zbuf[hit] >> 32).astype(np.int32).view(np.float32)
    rgb, depth = rgb.reshape(H, W, 3), depth.reshape(H, W)
    if gap_px > 0:
        fill_gaps(rgb, depth, gap_px)
    return np.clip(np.rint(rgb), 0, 255).astype(np.uint8), depth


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
    g = int(gap_px)
    drawn = (depth > 0).astype(np.uint8)
    # only empty pixels with something drawn within gap_px can be filled (skips the background)
    near = cv2.dilate(drawn, np.ones((2 * g + 1, 2 * g + 1), np.uint8))
    ye, xe = np.nonzero(near > drawn)
    if not len(ye):
        return 0
    pad = np.zeros((H + 2 * g, W + 2 * g), np.float32)
    pad[g:-g, g:-g] = depth
    n_dir = len(_DIRECTIONS)
    hz = np.zeros((n_dir, len(ye)), np.float32)  # first drawn pixel along each direction: depth,
    hs = np.zeros((n_dir, len(ye)), np.int32)  # its step (0 = none within gap_px)
    for k, (dx, dy) in enumerate(_DIRECTIONS):
        for s in range(g, 0, -1):  # nearest last: it overwrites farther ones
            z = pad[ye + g + dy * s, xe + g + dx * s]
            m = z > 0
            hz[k, m] = z[m]
            hs[k, m] = s
    got = hs > 0
    zmin = np.where(got, hz, np.inf).min(axis=0)
    same = got & (hz <= zmin * np.float32(1 + depth_jump))
    half = n_dir // 2  # direction k + half is opposite direction k
    bridged = same[:half] & same[half:]
    do = np.flatnonzero(bridged.sum(axis=0) >= min_lines)
    if not len(do):
        return 0
    bridged, hz, hs = bridged[:, do], hz[:, do], hs[:, do]
    # linear interpolation along each bridged line (the far side weighs less), averaged over them
    a, b = hs[:half].astype(np.float32), hs[half:].astype(np.float32)
    with np.errstate(invalid="ignore", divide="ignore"):
        wa = np.where(bridged, b / (a + b), np.float32(0))
        wb = np.where(bridged, a / (a + b), np.float32(0))
    w = np.concatenate([wa, wb])
    wsum = w.sum(axis=0)
    y, x = ye[do], xe[do]
    col = np.zeros((len(do), 3), np.float32)
    for k, (dx, dy) in enumerate(_DIRECTIONS):
        sy = np.clip(y + dy * hs[k], 0, H - 1)
        sx = np.clip(x + dx * hs[k], 0, W - 1)
        col += w[k, :, None] * rgb[sy, sx]
    depth[y, x] = (w * hz).sum(axis=0) / wsum
    rgb[y, x] = col / wsum[:, None]
    return len(do)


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
