"""``directfusion demo``: the whole chain runs offline and its figures are right."""

from __future__ import annotations

import re

import pytest

from directfusion.demo import Demo, DemoConfig

pytestmark = pytest.mark.slow  # every case runs the whole demo chain


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    """One ``directfusion demo -o OUT --frames 20 --seed 1`` (in-process, progress bars included):
    its exit code, its stdout, and the stage results the command printed (kept by wrapping
    ``Demo.run``; the chain itself runs untouched). Every test here reads this one run."""
    import contextlib
    import io

    from directfusion.cli.app import main

    out = tmp_path_factory.mktemp("demo")
    kept: list = []
    real = Demo.run

    def run(self):
        kept.extend(real(self))
        return kept

    text = io.StringIO()
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(text):
        mp.setattr(Demo, "run", run)
        code = main(["demo", "-o", str(out), "--frames", "20", "--seed", "1"])
    return out, kept, code, text.getvalue()


@pytest.fixture(scope="module")
def demo_results(demo_run):
    out, results, code, _ = demo_run
    assert code == 0
    return out, results


def _figure(results, stage, name):
    r = next(r for r in results if r.name == stage)
    return dict(r.figures)[name]


def _num(text):
    return float(re.match(r"[-+0-9.eE]+", str(text)).group(0))


def test_demo_runs_every_stage_and_writes_their_files(demo_results):
    out, results = demo_results
    assert [r.name for r in results] == ["calibrate", "render room", "align", "reconstruct", "evaluate"]
    assert (out / "calibration" / "rig.yaml").is_file()
    assert (out / "capture_d415" / "capture.yaml").is_file()
    assert (out / "capture_aligned" / "capture.yaml").is_file()
    assert (out / "config.yaml").is_file()
    for name in ("trajectory.tum", "keyframes.tum", "map.ply", "preview.png", "overview.png", "stats.json", "config.yaml"):
        assert (out / "reconstruction" / name).is_file(), name


def test_demo_calibration_recovers_the_synthetic_rig(demo_results):
    """The demo's calibrate step (demo.calibrate_synthetic_d415: rendered board images of the
    synthetic D415, calibrated as ``directfusion calibrate`` would): the rig it writes, its report
    and the board folders, and the errors against the true rig (issue 3, criterion 6)."""
    from directfusion.rig import Rig

    out, results = demo_results
    rig = Rig.load(out / "calibration" / "rig.yaml")
    assert list(rig.cameras) == ["left", "right", "rgb"] and (rig.depth_camera, rig.color_camera) == ("left", "rgb")
    assert (out / "calibration" / "calibration_report" / "report.md").is_file()
    assert sorted(p.name for p in (out / "calibration" / "boards").iterdir()) == ["board.yaml", "left", "rgb", "right", "truth.yaml"]
    assert _num(_figure(results, "calibrate", "focal length error (max)")) < 0.1
    assert _num(_figure(results, "calibrate", "baseline error (max)")) < 0.2
    assert _num(_figure(results, "calibrate", "rotation error (max)")) < 0.05


def test_demo_alignment_lands_depth_on_the_true_colour_depth(demo_results):
    _, results = demo_results
    assert _num(_figure(results, "align", "colour pixels with depth")) > 80
    # the capture carries sensor-like noise (sigma 5-15 mm at 2-3 m), so the median error is noise-dominated
    assert _num(_figure(results, "align", "depth error vs truth (median)")) < 10
    assert _num(_figure(results, "align", "depth within 1 cm of truth")) > 55


def test_demo_reconstruction_follows_the_true_trajectory_and_surfaces(demo_results):
    _, results = demo_results
    rec = dict(next(r for r in results if r.name == "reconstruct").figures)
    assert rec["frames tracked"].startswith("20 (20 ok")
    assert _num(rec["frames fused"]) >= 10
    # criterion 3's bounds (ATE <= 1 cm with noise; the fuse bound: stable surfels within 5 mm on average)
    assert _num(_figure(results, "evaluate", "ATE (RMSE)")) < 10
    assert _num(_figure(results, "evaluate", "surface error (mean)")) < 5
    assert _num(_figure(results, "evaluate", "surfels within 1 cm")) > 90
    assert _num(_figure(results, "evaluate", "fps (reconstruct)")) > 0


def test_demo_evaluation_matches_directfusion_evaluate(demo_results, cli):
    import json

    out, results = demo_results
    r = cli("evaluate", out / "reconstruction" / "trajectory.tum", "--gt", out / "capture_d415" / "groundtruth.tum", "--json",
            out / "eval.json")
    assert r.code == 0, r.stderr
    ate_mm = json.loads((out / "eval.json").read_text())["ate_m"]["rmse"] * 1e3
    assert abs(ate_mm - _num(_figure(results, "evaluate", "ATE (RMSE)"))) < 0.01


def test_demo_cli_prints_the_summary_table(demo_run):
    _, results, code, stdout = demo_run
    assert code == 0
    assert "directfusion demo" in stdout and "focal length error" in stdout
    for figure in ("ATE", "surface error", "fps"):
        assert figure in stdout
    for r in results:  # every stage's row, with its figures' values as the stages gave them
        assert r.name in stdout
        assert all(str(v) in stdout for _, v in r.figures if len(str(v)) < 40), r.name


def test_demo_cli_options_reach_the_demo(cli, tmp_path, monkeypatch):
    """--frames, --no-noise, --seed and --workers end up in the DemoConfig the command runs (the
    chain itself is the module's one run above; here only what the command hands it is looked at)."""
    seen = []

    def run(self):
        seen.append(self.config)
        return []

    monkeypatch.setattr(Demo, "run", run)
    r = cli("demo", "-o", tmp_path / "d", "--frames", "10", "--no-noise", "--seed", "3", "-j", "1")
    assert r.code == 0, r.stderr
    assert seen == [DemoConfig(frames=10, noise=False, seed=3, workers=1)]
    r = cli("demo", "-o", tmp_path / "e", "--frames", "9")
    assert r.code == 2 and seen == [DemoConfig(frames=10, noise=False, seed=3, workers=1)]  # below the minimum: refused
