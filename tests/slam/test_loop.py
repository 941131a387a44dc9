"""Loop closing's parts on their own: the place descriptor, the place database, the config's
bounds and the closure record (whole-system loops: tests/slam/test_system.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from directfusion.config import ConfigError, from_mapping
from directfusion.errors import TrackingError
from directfusion.slam.loop import LoopClosure, LoopConfig, PlaceDatabase, thumbnail_descriptor
from directfusion.slam.mapping import ConstraintGate, ConstraintNoise


def _scene(seed: int, shape=(120, 160)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.kron(rng.integers(0, 255, (shape[0] // 8, shape[1] // 8)), np.ones((8, 8))).astype(np.uint8)


def test_thumbnail_descriptor_is_zero_mean_unit_norm_and_brightness_invariant():
    img = _scene(0)
    d = thumbnail_descriptor(img, (32, 24))
    assert d.shape == (32 * 24,) and d.dtype == np.float32
    assert abs(float(d.mean())) < 1e-6 and math.isclose(float(np.linalg.norm(d)), 1.0, rel_tol=1e-5)
    brighter = np.clip(img.astype(np.int32) // 2 + 60, 0, 255).astype(np.uint8)  # gain and offset
    assert float(d @ thumbnail_descriptor(brighter, (32, 24))) > 0.99
    assert float(d @ thumbnail_descriptor(_scene(1), (32, 24))) < 0.5  # another place
    flat = thumbnail_descriptor(np.full((120, 160), 77, np.uint8), (32, 24))
    assert not flat.any()  # no texture: no direction, similar to nothing
    with pytest.raises(TrackingError, match=r"expected an \(H, W\) image"):
        thumbnail_descriptor(np.zeros((4, 4, 3), np.uint8))


def test_place_database_returns_the_most_similar_older_places():
    db = PlaceDatabase(24 * 32)
    descs = {i: thumbnail_descriptor(_scene(i)) for i in range(5)}
    for i, d in descs.items():
        db.add(i, d)
    assert len(db) == 5
    q = thumbnail_descriptor(_scene(3))
    assert db.query(q, max_id=10, k=1, min_similarity=0.5)[0][0] == 3
    assert all(i <= 2 for i, _ in db.query(q, max_id=2, k=5, min_similarity=-1.0))  # only older ones
    assert db.query(q, max_id=10, k=5, min_similarity=0.999) == [(3, pytest.approx(1.0, abs=1e-5))]
    sims = [s for _, s in db.query(q, max_id=10, k=5, min_similarity=-1.0)]
    assert sims == sorted(sims, reverse=True) and len(sims) == 5
    db.remove(3)
    assert len(db) == 4 and 3 not in [i for i, _ in db.query(q, max_id=10, k=5, min_similarity=-1.0)]
    assert PlaceDatabase(8).query(np.zeros(8, np.float32), 10, 3, 0.0) == []


def test_place_database_grows_and_compacts_removed_rows():
    db = PlaceDatabase(4)
    rng = np.random.default_rng(2)
    vecs = rng.standard_normal((200, 4)).astype(np.float32)
    vecs /= np.linalg.norm(vecs, axis=1, keepdims=True)
    for i in range(200):
        db.add(i, vecs[i])
        if i % 2:
            db.remove(i - 1)  # every even place culled once the next one comes
    assert len(db) == 100
    got = db.query(vecs[151], max_id=1000, k=1, min_similarity=-1.0)
    assert got[0][0] == 151 and got[0][1] == pytest.approx(1.0, abs=1e-5)
    assert all(i % 2 for i, _ in db.query(vecs[151], max_id=1000, k=200, min_similarity=-1.0))


def test_loop_config_declares_its_bounds_and_shares_the_noise_model():
    assert isinstance(LoopConfig().noise, ConstraintNoise)
    with pytest.raises(ConfigError, match=r"^min_inliers: expected an integer >= 6, got 5$"):
        LoopConfig(min_inliers=5)
    with pytest.raises(ConfigError, match=r"^min_similarity: expected a number in \[-1, 1\], got 1\.5$"):
        LoopConfig(min_similarity=1.5)
    with pytest.raises(ConfigError, match=r"^thumbnail: expected two sizes >= 4, got \[2, 24\]$"):
        LoopConfig(thumbnail=(2, 24))
    with pytest.raises(ConfigError, match=r"^loop\.noise\.sigma_rotation_deg: expected a number > 0, got 0\.0$"):
        from_mapping(LoopConfig, {"noise": {"sigma_rotation_deg": 0}}, "loop")
    assert from_mapping(LoopConfig, {"thumbnail": [16, 12]}, "loop").thumbnail == (16, 12)


def test_the_refinement_gate_is_local_mappings_type_with_loop_closings_bounds(caplog):
    assert LoopConfig().refine_gate == ConstraintGate(min_inlier_share=0.5, max_correction_m=0.05, max_correction_deg=3.0)
    # a section that sets one bound keeps loop closing's other ones, not the class's
    assert from_mapping(LoopConfig, {"refine_gate": {"max_correction_m": 0.04}}, "loop").refine_gate == ConstraintGate(
        max_correction_m=0.04, max_correction_deg=3.0)
    # the flat options of an earlier config.yaml are read in the gate, with a note
    old = {"min_refine_inliers": 0.4, "max_refine_disagreement_m": 0.05, "max_refine_disagreement_deg": 2.0}
    with caplog.at_level("WARNING", logger="directfusion.config"):
        cfg = from_mapping(LoopConfig, old, "loop")
    assert cfg == LoopConfig(refine_gate=ConstraintGate(0.4, 0.05, 2.0))
    assert "max_refine_disagreement_deg -> refine_gate.max_correction_deg" in caplog.records[0].getMessage()
    with pytest.raises(ConfigError, match=r"^loop\.min_refine_inliers: given twice, also as loop\.refine_gate\.min_inlier_share"):
        from_mapping(LoopConfig, {"min_refine_inliers": 0.4, "refine_gate": {"min_inlier_share": 0.5}}, "loop")


def test_a_closure_reports_plain_numbers():
    lc = LoopClosure(keyframe=40, candidate=3, similarity=0.91, matches=120, inliers=80, agreement_3d=0.8,
                     refined=True, error_m=float("nan"), error_deg=0.4, optimised=False)
    d = lc.to_dict()
    assert d["keyframe"] == 40 and d["candidate"] == 3 and d["optimised"] is False
    assert d["error_m"] is None  # NaN is not JSON
