"""``directfusion demo``: the whole chain runs offline and its figures are right."""

from __future__ import annotations

import re

import pytest

from directfusion.demo import Demo, DemoConfig


@pytest.fixture(scope="module")
def demo_results(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    return out, Demo(out, DemoConfig(frames=20, seed=1)).run()


def _figure(results, stage, name):
    r = next(r for r in results if r.name == stage)
    return dict(r.figures)[name]


def _num(text):
    return float(re.match(r"[-+0-9.eE]+", str(text)).group(0))


def test_demo_runs_every_stage_and_writes_their_files(demo_results):
    out, results = demo_results
    assert [r.name for r in results][:3] == ["calibrate", "render room", "align"]
    assert (out / "calibration" / "rig.yaml").is_file()
    assert (out / "capture_d415" / "capture.yaml").is_file()
    assert (out / "capture_aligned" / "capture.yaml").is_file()
    assert (out / "config.yaml").is_file()


def test_demo_calibration_recovers_the_synthetic_rig(demo_results):
    _, results = demo_results
    assert _num(_figure(results, "calibrate", "focal length error (max)")) < 0.1
    assert _num(_figure(results, "calibrate", "baseline error (max)")) < 0.2
    assert _num(_figure(results, "calibrate", "rotation error (max)")) < 0.05


def test_demo_alignment_lands_depth_on_the_true_colour_depth(demo_results):
    _, results = demo_results
    assert _num(_figure(results, "align", "colour pixels with depth")) > 80
    # the capture carries sensor-like noise (sigma 5-15 mm at 2-3 m), so the median error is noise-dominated
    assert _num(_figure(results, "align", "depth error vs truth (median)")) < 10
    assert _num(_figure(results, "align", "depth within 1 cm of truth")) > 55


def test_demo_cli_prints_the_summary_table(cli, tmp_path):
    r = cli("demo", "-o", tmp_path / "d", "--frames", "10", "--no-noise")
    assert r.code == 0, r.stderr
    assert "directfusion demo" in r.stdout and "focal length error" in r.stdout
