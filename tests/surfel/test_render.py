"""The renderer: z-buffered disk splats, back-face culling, viewpoints, pose parsing, previews."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from directfusion.surfel import FusionConfig, SurfelMap
from directfusion.surfel.render import (
    BACKGROUND,
    PoseSpecError,
    depth_units,
    fill_gaps,
    look_at,
    overview_pose,
    parse_pose,
    parse_preview_pose,
    preview_intrinsics,
    render_cloud,
    splat,
    render_previews,
)


def _grid(z: float, colour, n=40, spacing=0.02, normal=(0, 0, -1)):
    x, y = np.meshgrid((np.arange(n) - n / 2) * spacing, (np.arange(n) - n / 2) * spacing)
    P = np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], 1)
    N = np.tile(np.asarray(normal, float), (len(P), 1))
    C = np.tile(np.asarray(colour, np.uint8), (len(P), 1))
    return P, N, C, np.full(len(P), spacing * 0.8)


def test_splat_zbuffer_and_backface_culling(intr):
    Pa, Na, Ca, ra = _grid(2.0, (255, 0, 0))  # red plane at 2 m, facing the camera
    Pb, Nb, Cb, rb = _grid(1.5, (0, 0, 255))  # blue plane in front of it
    P, N, C, r = (np.concatenate(x) for x in ((Pa, Pb), (Na, Nb), (Ca, Cb), (ra, rb)))
    rgb, depth = splat(P, N, C, r, np.eye(4), intr, shading=0.0)
    cy, cx = intr.height // 2, intr.width // 2
    assert tuple(rgb[cy, cx]) == (0, 0, 255) and depth[cy, cx] == pytest.approx(1.5)
    assert tuple(rgb[0, 0]) == BACKGROUND and depth[0, 0] == 0  # background
    # disks fill the gaps between surfel centres: a solid patch, no holes
    filled = depth > 0
    assert filled[cy - 10 : cy + 10, cx - 10 : cx + 10].all()
    # turn the blue plane's normals away: it is culled and the red one shows through
    rgb2, depth2 = splat(P, np.concatenate([Na, -Nb]), C, r, np.eye(4), intr, shading=0.0)
    assert tuple(rgb2[cy, cx]) == (255, 0, 0) and depth2[cy, cx] == pytest.approx(2.0)
    rgb3, _ = splat(P, np.concatenate([Na, -Nb]), C, r, np.eye(4), intr, shading=0.0, backface_cull=False)
    assert tuple(rgb3[cy, cx]) == (0, 0, 255)
    with pytest.raises(ValueError, match="colors"):
        splat(P, N, C[:-1], r, np.eye(4), intr)


def test_fill_gaps_closes_cracks_not_gaps_or_outlines():
    H, W = 60, 90
    v, u = np.mgrid[0:H, 0:W]
    depth = (1.0 + 0.002 * u).astype(np.float32)  # a plane sloping away to the right
    rgb = np.repeat((u * 2.0)[..., None], 3, axis=2).astype(np.float32)
    depth[:, 20:22] = 0  # a crack 2 px wide: filled (its pixels are within 2 px of both sides)
    depth[:, 50:56] = 0  # a gap 6 px wide: stays open
    depth[30, 70] = depth[10, 80] = 0  # pinholes
    depth[40:, 60:] += 1.0  # a step of 1 m: the surface behind ...
    depth[40, 60:] = 0  # ... and a crack along the step: both sides are not one surface
    truth = (1.0 + 0.002 * u).astype(np.float32)
    n = fill_gaps(rgb, depth, gap_px=2)
    assert n == 2 * (H - 2) + 2  # the crack's ends on the image's edge have surface on one line only
    assert np.allclose(depth[1:-1, 20:22], truth[1:-1, 20:22], atol=1e-5) and (depth[0, 20:22] == 0).all()
    assert np.allclose(rgb[1:-1, 21, 0], 42.0, atol=1e-3)  # colours interpolated too
    assert depth[30, 70] == pytest.approx(truth[30, 70], abs=1e-5)
    assert (depth[:, 50:56] == 0).all() and (depth[40, 60:] == 0).all()
    # the outline of a surface does not grow: a square alone in an empty view gets nothing
    sq = np.zeros((H, W), np.float32)
    sq[20:40, 30:60] = 1.0
    assert fill_gaps(np.zeros((H, W, 3), np.float32), sq, gap_px=3) == 0 and (sq > 0).sum() == 600


def test_splat_fills_cracks_between_disks_of_one_surface(intr):
    """Disks smaller than their spacing leave cracks; ``gap_px`` closes them at the plane's depth."""
    P, N, C, r = _grid(2.0, (0, 200, 0), spacing=0.02)
    r = np.full(len(P), 0.006)  # 0.006 m at 2 m is < 1 px below the half spacing: cracks open
    cy, cx = intr.height // 2, intr.width // 2
    _, d0 = splat(P, N, C, r, np.eye(4), intr, shading=0.0, gap_px=0)
    rgb, d = splat(P, N, C, r, np.eye(4), intr, shading=0.0)
    patch = (slice(cy - 10, cy + 10), slice(cx - 10, cx + 10))
    assert not (d0[patch] > 0).all() and (d[patch] > 0).all()
    assert np.allclose(d[patch], 2.0, atol=1e-4) and (rgb[patch] == (0, 200, 0)).all()


def test_look_at_and_overview_frame_the_map(intr):
    T = look_at([0, -1, -3.0], [0, 0, 0], up=[0, -1, 0])
    assert np.allclose(T[:3, 2], np.array([0, 1, 3.0]) / np.sqrt(10))  # looks at the target
    assert T[:3, 1] @ np.array([0, -1, 0]) < 0  # image down is world down
    assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3)) and np.linalg.det(T[:3, :3]) > 0
    P, N, C, r = _grid(2.0, (0, 200, 0), n=60, spacing=0.05)
    cams = np.stack([np.eye(4)] * 3)
    K = preview_intrinsics(160, 120)
    Tov = overview_pose(P, cams, K)
    rgb, depth = splat(P, N, C, r, Tov, K)
    assert (depth > 0).mean() > 0.1  # the whole patch is in view and covers the image well
    uv = K.project((P - Tov[:3, 3]) @ Tov[:3, :3])
    inside = (uv[:, 0] > -0.5) & (uv[:, 0] < 159.5) & (uv[:, 1] > -0.5) & (uv[:, 1] < 119.5)
    assert 0.95 <= inside.mean()  # framed: 97 % of the surfels by design
    box_centre = 0.5 * (np.percentile(uv, 1.5, axis=0) + np.percentile(uv, 98.5, axis=0))
    assert np.allclose(box_centre, [79.5, 59.5], atol=6)  # centred


def test_parse_preview_pose():
    assert parse_preview_pose("overview") == ("overview", None)
    assert parse_preview_pose(" First ") == ("first", None)
    assert parse_preview_pose("frame:12") == ("frame", 12)
    kind, T = parse_preview_pose("1,2,3, 0,0,0,1")
    assert kind == "pose" and np.allclose(T[:3, 3], [1, 2, 3]) and np.allclose(T[:3, :3], np.eye(3))
    with pytest.raises(PoseSpecError, match="quaternion norm 2"):
        parse_preview_pose("0 0 0 0 0 0 2")
    with pytest.raises(PoseSpecError, match="expected overview"):
        parse_preview_pose("sideways")


def test_render_of_a_fused_map_matches_the_input_view(room, intr, scene):
    m = SurfelMap(intr, FusionConfig(stride=1, stable_confidence=0.5))
    T = scene.yaw_pose(25)
    depth, color, _ = room.render(T, intr)
    for k in range(3):
        m.integrate(depth, color, T, k, k)
    c = m.export()
    rgb, d = splat(c.positions, c.normals, c.colors, c.radii, T, intr, shading=0.0)
    inner = (slice(4, -4), slice(4, -4))
    rgb2, d2 = m.render(T, shading=0.0)  # the map's own renderer (frustum-culled blocks)
    assert np.array_equal(d2, d) and np.array_equal(rgb2, rgb)
    assert (d[inner] > 0).mean() > 0.98
    assert np.abs(d[inner] - depth[inner])[d[inner] > 0].mean() < 0.01
    assert np.abs(rgb[inner].astype(int) - color[inner]).mean() < 6


def test_parse_preview_pose_never_fails_unexpectedly():
    from hypothesis import given, settings
    from hypothesis import strategies as st

    @settings(max_examples=200, deadline=None)
    @given(st.one_of(st.text(max_size=40), st.lists(st.floats(allow_nan=True), min_size=7, max_size=7).map(
        lambda v: ",".join(repr(x) for x in v))))
    def check(spec):
        try:
            kind, value = parse_preview_pose(spec)
        except PoseSpecError as e:
            assert "--preview-pose" in str(e) and "\n" not in str(e)
        else:
            assert kind in ("overview", "first", "last", "frame", "pose")
            if kind == "pose":
                assert np.all(np.isfinite(value)) and np.allclose(value[:3, :3] @ value[:3, :3].T, np.eye(3))

    check()


def _fused_room(room, intr, scene, yaws=(0, 8, 16, 24, 32), repeats=3):
    m = SurfelMap(intr, FusionConfig(stride=1, stable_confidence=0.5))
    t = 0
    for yaw in yaws:
        T = scene.yaw_pose(yaw, (0.05, 0.0, 0.1))
        depth, color, _ = room.render(T, intr)
        for _ in range(repeats):
            m.integrate(depth, color, T, float(t), t)
            t += 1
    return m


def test_render_cloud_at_an_unfused_pose_matches_the_true_view(room, intr, scene):
    """A pose between the fused ones, moved sideways: the render is the room's exact view."""
    cloud = _fused_room(room, intr, scene).export()
    T = scene.yaw_pose(12, (0.15, 0.0, 0.0))
    depth, color, _ = room.render(T, intr)
    rgb, d = render_cloud(cloud, T, intr)
    inner = (slice(3, -3), slice(3, -3))
    got = d[inner] > 0
    assert got.mean() > 0.98
    err = np.abs(d[inner] - depth[inner])[got]
    assert np.median(err) < 0.005 and np.percentile(err, 95) < 0.03
    assert np.abs(rgb[inner].astype(int) - color[inner])[got].mean() < 6
    # the depth in units of a rig (mm): 0 where nothing was rendered, rounded elsewhere
    units = depth_units(d, 0.001)
    assert units.dtype == np.uint16 and np.array_equal(units > 0, d > 0)
    assert np.abs(units[d > 0] * 0.001 - d[d > 0]).max() <= 0.0005 + 1e-6


def test_render_cloud_ignores_lens_distortion(room, intr, scene):
    """The view is pinhole with the camera's K: a distorted camera renders as its pinhole self."""
    from directfusion.camera import Distortion, Intrinsics

    cloud = _fused_room(room, intr, scene, yaws=(10,), repeats=2).export()
    dist = Intrinsics(intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy,
                      Distortion("plumb_bob", (0.2, -0.3, 0.0, 0.0, 0.1)))
    T = scene.yaw_pose(10, (0.05, 0.0, 0.1))
    a = render_cloud(cloud, T, dist)
    b = render_cloud(cloud, T, intr)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def test_depth_units_rejects_what_uint16_cannot_hold():
    d = np.array([[0.0, 1.0, 13.2, np.inf]], np.float32)
    assert depth_units(d, 0.0002).tolist() == [[0, 5000, 0, 0]]  # 13.2 m is 66000 TUM units


def test_parse_pose_tum_order():
    T = parse_pose("1 2 3 0 0 0.7071068 0.7071068")
    assert np.allclose(T[:3, 3], [1, 2, 3])
    assert np.allclose(T[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-6)  # 90 deg about z
    assert parse_pose("1 2 3") is None and parse_pose("a b c d e f g") is None
    with pytest.raises(PoseSpecError, match=r"^--pose '0 0 0 0 0 0 0': quaternion norm 0 is not 1$"):
        parse_pose("0 0 0 0 0 0 0")
    with pytest.raises(PoseSpecError, match="finite"):
        parse_pose("1e9 0 0 0 0 0 1")


def test_previews_first_view_and_overview(room, intr, scene):
    from directfusion.surfel import fuse_capture

    items = []
    for k in range(6):
        d, c, _ = room.render(scene.yaw_pose(4.0 * k), intr)
        items.append((float(k), d, c))
    cap = scene.ArrayCapture(intr, items)
    from directfusion.io.trajectory import Trajectory

    traj = Trajectory(np.arange(6.0), np.stack([scene.yaw_pose(4.0 * k) for k in range(6)]))
    res = fuse_capture(cap, traj, FusionConfig(stride=1, stable_confidence=0.5))
    images, views = render_previews(res)
    assert set(views) == {"preview", "overview"} and views["preview"]["view"] == "frame 0 (first)"
    assert np.allclose(views["preview"]["T_world_cam"], scene.yaw_pose(0.0))
    first = images["preview"]
    depth, color, _ = room.render(scene.yaw_pose(0.0), intr)
    got = (first != BACKGROUND).any(axis=2)[4:-4, 4:-4]
    assert first.shape == color.shape and got.mean() > 0.9
    assert np.abs(first[4:-4, 4:-4].astype(int) - color[4:-4, 4:-4])[got].mean() < 6
    over = images["overview"]
    assert (over != BACKGROUND).any(axis=2).mean() > 0.1
    assert not np.allclose(views["overview"]["T_world_cam"], views["preview"]["T_world_cam"])


# -- plain-numpy references of the renderer's kernels (the implementation before they were compiled)

def _splat_reference(positions, normals, colors, radii, T_world_cam, intrinsics, *, background=BACKGROUND,
                     shading=0.35, backface_cull=True, max_splat_px=4, gap_px=2):
    n = len(np.asarray(radii).reshape(-1))
    P = np.ascontiguousarray(np.asarray(positions).T, np.float32)
    N = np.ascontiguousarray(np.asarray(normals).T, np.float32)
    C = np.asarray(colors)
    if C.shape != (n, 3):
        raise ValueError(f"colors: expected shape ({n}, 3), got {C.shape}")
    r = np.asarray(radii, np.float32).reshape(n)
    T = np.asarray(T_world_cam, np.float64)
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
        _fill_gaps_reference(rgb, depth, gap_px)
    return np.clip(np.rint(rgb), 0, 255).astype(np.uint8), depth


_DIRECTIONS = ((1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1))


def _fill_gaps_reference(rgb, depth, gap_px=2, min_lines=2, depth_jump=0.05):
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


def _room_view(room, intr, scene):
    """The map of a small yaw sweep of the room and the middle view's pose."""
    m = SurfelMap(intr, FusionConfig(stride=1, stable_confidence=0.5))
    for k in range(5):
        T = scene.yaw_pose(6.0 * k)
        depth, color, _ = room.render(T, intr)
        m.integrate(depth, color, T, k, k)
    return m.export(), scene.yaw_pose(12.0)


@pytest.mark.parametrize("shading", [0.0, 0.35])
def test_splat_kernels_match_the_numpy_reference(room, intr, scene, shading):
    """Bit for bit, ties between disks meeting a pixel at one depth (common on a plane) included."""
    cloud, T = _room_view(room, intr, scene)
    T = T @ np.array([[1, 0, 0, 0.05], [0, 1, 0, -0.03], [0, 0, 1, 0.1], [0, 0, 0, 1.0]])  # an unfused view
    args = (cloud.positions, cloud.normals, cloud.colors, cloud.radii, T, intr)
    rgb, depth = splat(*args, shading=shading, gap_px=0)
    rgb_ref, depth_ref = _splat_reference(*args, shading=shading, gap_px=0)
    assert (depth > 0).mean() > 0.5
    np.testing.assert_array_equal(depth, depth_ref)
    np.testing.assert_array_equal(rgb, rgb_ref)
    rgb, depth = splat(*args, shading=shading)  # and with the cracks filled
    rgb_ref, depth_ref = _splat_reference(*args, shading=shading)
    np.testing.assert_array_equal(depth, depth_ref)
    np.testing.assert_array_equal(rgb, rgb_ref)


def test_fill_gaps_kernel_matches_the_numpy_reference(room, intr, scene):
    cloud, T = _room_view(room, intr, scene)
    rgb8, depth = splat(cloud.positions, cloud.normals, cloud.colors, cloud.radii, T, intr, gap_px=0)
    rng = np.random.default_rng(3)
    holes = rng.random(depth.shape) < 0.15  # pinholes and short cracks everywhere
    depth[holes] = 0
    rgb = rgb8.astype(np.float32)
    rgb_ref, depth_ref = rgb.copy(), depth.copy()
    n = fill_gaps(rgb, depth, 2)
    n_ref = _fill_gaps_reference(rgb_ref, depth_ref, 2)
    assert n == n_ref > 100
    np.testing.assert_array_equal(depth, depth_ref)
    np.testing.assert_array_equal(rgb, rgb_ref)
