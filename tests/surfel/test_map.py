"""SurfelMap: fusion, stability, removal, anchors, bad input, map-size independence, threads."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest

from directfusion.camera import Distortion, Intrinsics
from directfusion.errors import DirectFusionError, ImageError, RigError
from directfusion.geometry import NonRigidError, make_T, so3_exp
from directfusion.surfel import FusionConfig, SurfelMap
from directfusion.surfel.config import SurfelStorage


def _fuse(m: SurfelMap, room, poses, intr, start=0, noise=None, seed=0):
    rng = np.random.default_rng(seed)
    stats = []
    for k, T in enumerate(poses):
        depth, color, _ = room.render(T, intr)
        if noise:
            depth = depth + rng.normal(0, noise, depth.shape).astype(np.float32)
        stats.append(m.integrate(depth, color, T, (start + k) / 30, start + k))
    return stats


def _snapshot(m: SurfelMap) -> dict[str, np.ndarray]:
    return {k: v.copy() for k, v in m.store.fields.items()} | {"counts": np.array(list(m.counts().values()))}


def test_first_frame_creates_exact_surfels(room, intr, scene):
    m = SurfelMap(intr, FusionConfig(stride=2))
    T = scene.yaw_pose(20, (0.1, 0.2, -0.3))
    depth, color, n_cam = room.render(T, intr)
    st = m.integrate(depth, color, T, 1.5, 7, anchor=3)
    assert st.status == "fused" and st.new == st.cells == len(m) and st.matched == 0
    a = m.surfel_arrays()
    assert room.distance_to_surface(a["position"]).max() < 1e-4  # raw depth: on the surface
    # normals: the true wall normals away from the room's corners, unit length
    assert np.allclose(np.linalg.norm(a["normal"], axis=1), 1, atol=1e-5)
    n_world = n_cam.reshape(-1, 3) @ T[:3, :3].T
    assert np.median(np.abs(a["normal"] @ np.array([0, 0, 1.0]))) > 0.5  # mostly the far wall (z)
    assert (np.einsum("ij,ij->i", a["normal"], a["position"] - T[:3, 3]) < 0).all()  # face the camera
    assert np.unique(n_world.round(3), axis=0).shape[0] <= 6
    assert (a["anchor"] == 3).all() and (a["last_time"] == 1.5).all() and (a["init_tick"] == 0).all()
    # eq. 18 on a wall: r = d sqrt(2) / (f |n_z|)
    f = 0.5 * (intr.fx + intr.fy)
    pc = (a["position"] - T[:3, 3]) @ T[:3, :3]
    nc = a["normal"] @ T[:3, :3]
    expect = pc[:, 2] * math.sqrt(2) / (f * np.maximum(np.abs(nc[:, 2]), 0.5))
    assert np.median(np.abs(a["radius"] / expect - 1)) < 0.01
    # colours are the room's
    assert np.abs(a["color"] - room.colour(a["position"])).mean() < 3.0


def test_same_view_fuses_without_new_surfels_and_becomes_stable(room, intr, scene):
    cfg = FusionConfig(stride=1, stable_confidence=3.0)
    m = SurfelMap(intr, cfg)
    T = scene.yaw_pose(-30)
    s = _fuse(m, room, [T] * 8, intr)
    n0 = s[0].new
    assert all(x.new == 0 for x in s[1:]) and all(x.matched == n0 for x in s[1:])
    assert len(m) == n0
    a = m.surfel_arrays()
    # confidences add up: 8 x the Keller weight (>= 3 for most)
    assert a["confidence"].max() == pytest.approx(8.0, rel=1e-3)
    assert m.counts()["stable"] == int(np.count_nonzero(a["confidence"] >= 3.0))
    assert len(m.export(stable_only=True)) == m.counts()["stable"] > 0.5 * n0
    assert room.distance_to_surface(a["position"]).max() < 1e-4


def test_noisy_frames_average_towards_the_surface(room, intr, scene):
    cfg = FusionConfig(stride=2, stable_confidence=6.0)
    m = SurfelMap(intr, cfg)
    poses = [scene.yaw_pose(10 + 0.4 * k, (0.01 * k, 0, 0)) for k in range(40)]
    sigma = 0.01
    _fuse(m, room, poses, intr, noise=sigma, seed=1)
    cloud = m.export()
    d = room.distance_to_surface(cloud.positions)
    assert len(cloud) > 2000
    assert d.mean() < 0.35 * sigma  # one raw measurement: 0.8 sigma mean |error|
    # no duplicate layers: about one surfel per grid cell of the view
    cells = (intr.width // 2) * (intr.height // 2)
    assert len(m) < 1.6 * cells


@pytest.mark.slow
def test_fusing_the_same_frames_twice_adds_no_layer(room, intr, scene):
    cfg = FusionConfig(stable_confidence=6.0)
    m = SurfelMap(intr, cfg)
    poses = [scene.yaw_pose(-40 + 2 * k, (0.0, 0.05 * math.sin(k / 5), 0.02 * k)) for k in range(40)]
    _fuse(m, room, poses, intr, noise=0.003, seed=2)
    n1 = m.counts()
    _fuse(m, room, poses, intr, start=40, noise=0.003, seed=3)
    n2 = m.counts()
    assert n2["stable"] < 1.05 * n1["stable"]
    assert n2["surfels"] < 1.05 * n1["surfels"]


def test_free_space_violation_removes_unstable_surfels(intr, scene):
    cfg = FusionConfig(stride=2, stable_confidence=100.0)  # nothing becomes stable
    m = SurfelMap(intr, cfg)
    T = np.eye(4)
    color = np.full(intr.shape + (3,), 90, np.uint8)
    m.integrate(np.full(intr.shape, 1.5, np.float32), color, T, 0.0, 0)
    n0 = len(m)
    # the wall moved back: the old surfels float in free space in front of the new measurement
    st = m.integrate(np.full(intr.shape, 2.5, np.float32), color, T, 0.1, 1)
    assert st.removed_free_space > 0.9 * n0
    z = m.surfel_arrays()["position"][:, 2]
    assert (np.abs(z - 2.5) < 1e-4).mean() > 0.9


def test_stable_surfels_survive_a_violation_but_lose_confidence(intr):
    cfg = FusionConfig(stride=2, stable_confidence=2.0)
    m = SurfelMap(intr, cfg)
    color = np.full(intr.shape + (3,), 90, np.uint8)
    for k in range(5):
        m.integrate(np.full(intr.shape, 1.5, np.float32), color, np.eye(4), 0.1 * k, k)
    counts0 = m.counts()
    c0 = m.surfel_arrays()["confidence"]
    st = m.integrate(np.full(intr.shape, 2.5, np.float32), color, np.eye(4), 1.0, 5)
    a = m.surfel_arrays()
    near = np.abs(a["position"][:, 2] - 1.5) < 1e-3
    assert counts0["unstable"] > 0
    assert st.removed_free_space == counts0["unstable"]  # unstable ones go, stable ones stay...
    assert near.sum() == counts0["stable"]
    assert a["confidence"][near].sum() < c0[c0 >= 2.0].sum()  # ...but pay for it
    assert m.counts()["stable"] == int(np.count_nonzero(a["confidence"] >= 2.0))


def test_unstable_surfels_time_out_even_out_of_view(room, intr, scene):
    cfg = FusionConfig(stride=2, stable_confidence=1e6, unstable_timeout=5, storage=SurfelStorage(sweep_blocks=4))
    m = SurfelMap(intr, cfg)
    _fuse(m, room, [scene.yaw_pose(0)], intr)
    first = len(m)
    # look the other way for a while: the first surfels are never seen again
    _fuse(m, room, [scene.yaw_pose(180)] * 60, intr, start=1)
    a = m.surfel_arrays()
    assert not (a["init_tick"] == 0).any()
    assert len(m) < first + 2 * (intr.width * intr.height // 4)


def test_anchor_corrections_move_exactly_the_anchored_surfels(room, intr, scene):
    m = SurfelMap(intr, FusionConfig(stride=2))
    for kf, yaw in ((1, 0.0), (2, 120.0), (3, 240.0)):
        T = scene.yaw_pose(yaw)
        depth, color, _ = room.render(T, intr)
        m.integrate(depth, color, T, kf, kf, anchor=kf)
    before = m.surfel_arrays()
    C = make_T(so3_exp(np.array([0.02, -0.05, 0.03])), np.array([0.1, -0.2, 0.05]))
    moved = m.apply_anchor_corrections({1: C, 3: np.eye(4), 99: C})
    after = m.surfel_arrays()
    a1, a2, a3 = (before["anchor"] == k for k in (1, 2, 3))
    assert moved == a1.sum() + a3.sum()
    assert np.allclose(after["position"][a1], before["position"][a1] @ C[:3, :3].T + C[:3, 3], atol=1e-5)
    assert np.allclose(after["normal"][a1], before["normal"][a1] @ C[:3, :3].T, atol=1e-6)
    assert np.array_equal(after["position"][a2], before["position"][a2])
    assert np.allclose(after["position"][a3], before["position"][a3])
    # the moved surfels are found again in the corrected view (bounds were refreshed)
    T1 = C @ scene.yaw_pose(0.0)
    depth, color, _ = room.render(scene.yaw_pose(0.0), intr)
    st = m.integrate(depth, color, T1, 9.0, 9)
    assert st.matched > 0.9 * a1.sum() * 0.5
    with pytest.raises(NonRigidError, match="keyframe 1"):
        m.apply_anchor_corrections({1: 2 * np.eye(4)})


def test_bad_input_leaves_the_map_untouched(room, intr, scene):
    m = SurfelMap(intr, FusionConfig())
    T = scene.yaw_pose(10)
    depth, color, _ = room.render(T, intr)
    m.integrate(depth, color, T, 0.0, 0)
    snap = _snapshot(m)
    bad = T.copy()
    bad[0, 0] = np.nan
    with pytest.raises(NonRigidError, match="frame 1: T_world_cam: contains NaN"):
        m.integrate(depth, color, bad, 0.1, 1)
    scaled = T.copy()
    scaled[:3, :3] *= 1.1
    with pytest.raises(NonRigidError, match="not a rotation"):
        m.integrate(depth, color, scaled, 0.1, 1)
    with pytest.raises(ImageError):
        m.integrate(depth[:, :-1], color, T, 0.1, 1)
    with pytest.raises(DirectFusionError, match="timestamp"):
        m.integrate(depth, color, T, float("nan"), 1)
    st = m.integrate(np.zeros_like(depth), color, T, 0.1, 1)  # no depth at all
    assert st.status == "no_depth" and st.cells == 0 and st.new == 0
    st = m.integrate(np.full_like(depth, 50.0), color, T, 0.1, 1)  # all beyond max_depth
    assert st.status == "no_depth"
    after = _snapshot(m)
    assert all(np.array_equal(snap[k], after[k]) for k in snap)
    assert m.frames_fused == 1


def test_map_needs_pinhole_intrinsics():
    d = Intrinsics(64, 48, 50, 50, 32, 24, Distortion("plumb_bob", (0.1, 0, 0, 0, 0)))
    with pytest.raises(RigError, match="undistorted"):
        SurfelMap(d)


@pytest.mark.slow
def test_per_frame_work_does_not_grow_with_the_map(room, intr, scene):
    """Candidates touched per frame depend on the view, not on the surfels elsewhere."""
    m = SurfelMap(intr, FusionConfig(stable_confidence=3.0))
    view = [scene.yaw_pose(0.5 * k) for k in range(6)]
    _fuse(m, room, view, intr)
    base = _fuse(m, room, view, intr, start=6)[-1]
    # grow the map elsewhere: many other viewpoints around the room
    others = [scene.yaw_pose(60 + 4 * k, (0.0, 0.3 * math.sin(k), 0.0), pitch_deg=10 * math.cos(k)) for k in range(60)]
    _fuse(m, room, others, intr, start=12)
    assert len(m) > 4 * base.surfels
    again = _fuse(m, room, view, intr, start=72)[-1]
    assert again.candidates < 1.5 * base.candidates
    assert again.blocks < 1.5 * base.blocks


def test_concurrent_export_and_corrections_are_safe(room, intr, scene):
    m = SurfelMap(intr, FusionConfig())
    poses = [scene.yaw_pose(3 * k) for k in range(30)]
    frames = [room.render(T, intr)[:2] for T in poses]
    errors: list[BaseException] = []

    def fusion():
        try:
            for k, (T, (d, c)) in enumerate(zip(poses, frames)):
                m.integrate(d, c, T, k / 30, k, anchor=k // 10)
        except BaseException as e:  # pragma: no cover - reported below
            errors.append(e)

    th = threading.Thread(target=fusion)
    th.start()
    sizes = []
    while th.is_alive():
        c = m.export(stable_only=False)
        sizes.append(len(c))
        assert len(c.positions) == len(c.normals) == len(c.radii)
        m.apply_anchor_corrections({0: np.eye(4)})
    th.join()
    assert not errors
    assert m.counts()["surfels"] == len(m.export(stable_only=False))


def test_worker_thread_gives_the_same_map(room, intr, scene):
    """threads=2 (measurement and averaging in a worker) is bit-identical to threads=1."""
    poses = [scene.yaw_pose(-20 + 3 * k, (0.03 * k, 0.0, 0.0)) for k in range(25)]
    maps = []
    for th in (1, 2):
        m = SurfelMap(intr, FusionConfig(threads=th, stable_confidence=3.0))
        stats = _fuse(m, room, poses, intr, noise=0.01, seed=5)
        maps.append((m.surfel_arrays(), [(s.matched, s.new, s.removed_free_space, s.removed_unstable, s.stable)
                                         for s in stats]))
        m.close()
    (a1, s1), (a2, s2) = maps
    assert s1 == s2 and sum(x[2] for x in s1) > 0  # violations happened
    assert all(np.array_equal(a1[k], a2[k]) for k in a1)


def test_unstable_duplicates_of_a_cells_winner_are_merged(room, intr, scene):
    from directfusion.io.ply import SurfelCloud

    T = scene.yaw_pose(15)
    runs = {}
    for merge in (True, False):
        m = SurfelMap(intr, FusionConfig(stride=1, merge_duplicates=merge, threads=1))
        _fuse(m, room, [T] * 3, intr)
        base = m.export(stable_only=False)
        n0 = len(m)
        # an unstable copy of every surfel, 2 mm towards the camera: same cells, within the gates
        ray = base.positions - T[:3, 3]
        ray /= np.linalg.norm(ray, axis=1, keepdims=True)
        m.add_surfels(SurfelCloud(base.positions - 0.002 * ray.astype(np.float32), base.normals, base.colors,
                                  base.radii, np.full(n0, 0.1, np.float32)))
        assert len(m) == 2 * n0
        st = _fuse(m, room, [T], intr, start=3)[0]
        runs[merge] = (n0, st, len(m))
    n0, st, n = runs[True]
    assert st.removed_duplicate > 0.9 * n0 and n < 1.1 * n0 and st.new == 0
    assert st.matched > 0.9 * n0  # the confident originals won and were updated
    n0, st, n = runs[False]
    assert st.removed_duplicate == 0 and n == 2 * n0
