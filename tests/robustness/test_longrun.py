"""Long runs with bounded memory (marked ``longrun``: not in the default run; ``pytest -m longrun``).

A 2,000-frame synthetic capture (160x120, five laps of the room) is read, tracked and fused in a
subprocess while its RSS is sampled (robustness/memory.py); the growth after the warm-up must stay
small although the work keeps growing. ``track`` and ``fuse`` skip until they are on the branch.
The plain test at the bottom checks the marker plumbing (tests/conftest.py deselects ``longrun``
unless ``-m`` names it).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from robustness.harness import available_commands
from robustness.memory import profile_rss

FRAMES = 2000
ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def long_capture(tmp_path_factory):
    from directfusion.fixtures import SyntheticCapture
    from directfusion.fixtures.captures import write_synthetic_capture
    from robustness.corpus import small_rigs

    cap = SyntheticCapture(seed=11, form="registered", rig=small_rigs()[1], frames=FRAMES)
    return write_synthetic_capture(cap, tmp_path_factory.mktemp("longrun") / "capture")


READ_ALL = """
import sys
from directfusion.io import open_capture
with open_capture(sys.argv[1]) as cap:
    n = sum(1 for _ in cap)
assert n == int(sys.argv[2]), n
"""


@pytest.mark.longrun
def test_reading_a_long_capture_has_bounded_memory(long_capture, tmp_path):
    prof = profile_rss([str(long_capture), str(FRAMES)], tmp_path, base=[sys.executable, "-c", READ_ALL])
    print(f"read {FRAMES} frames: RSS growth {prof.growth_mib():.1f} MiB, peak {prof.peak_mib:.0f} MiB, "
          f"{prof.seconds[-1]:.1f} s")
    assert prof.returncode == 0, prof.stderr[-1000:]
    assert prof.growth_mib() < 10, f"RSS grew {prof.growth_mib():.1f} MiB (peak {prof.peak_mib:.0f} MiB)"


@pytest.mark.longrun
@pytest.mark.skipif("track" not in available_commands(), reason="command track is not on this branch yet (issue 5)")
def test_track_has_bounded_memory(long_capture, tmp_path):
    prof = profile_rss(["track", str(long_capture), "-o", str(tmp_path / "out")], tmp_path)
    print(f"track {FRAMES} frames: RSS growth {prof.growth_mib():.1f} MiB, peak {prof.peak_mib:.0f} MiB, "
          f"{prof.seconds[-1]:.1f} s")
    assert prof.returncode == 0, prof.stderr[-1000:]
    assert prof.growth_mib() < 64, f"RSS grew {prof.growth_mib():.1f} MiB over {FRAMES} frames (peak {prof.peak_mib:.0f})"


@pytest.mark.longrun
@pytest.mark.skipif("fuse" not in available_commands(), reason="command fuse is not on this branch yet (issue 6)")
def test_fuse_has_bounded_memory(long_capture, tmp_path):
    prof = profile_rss(["fuse", str(long_capture), "--trajectory", str(long_capture / "groundtruth.tum"),
                        "-o", str(tmp_path / "out")], tmp_path)
    print(f"fuse {FRAMES} frames: RSS growth {prof.growth_mib():.1f} MiB, peak {prof.peak_mib:.0f} MiB, "
          f"{prof.seconds[-1]:.1f} s")
    assert prof.returncode == 0, prof.stderr[-1000:]
    assert prof.growth_mib() < 64, f"RSS grew {prof.growth_mib():.1f} MiB over {FRAMES} frames (peak {prof.peak_mib:.0f})"


def _collect(*extra: str) -> str:
    r = subprocess.run([sys.executable, "-m", "pytest", "--collect-only", "-q", "-p", "no:cacheprovider",
                        str(Path(__file__).relative_to(ROOT)), *extra], cwd=ROOT, capture_output=True, text=True,
                       timeout=120)
    return r.stdout + r.stderr


def test_longrun_is_deselected_by_default_and_selected_on_request():
    names = [n for n, f in globals().items() if n.startswith("test_") and hasattr(f, "pytestmark")
             and any(m.name == "longrun" for m in f.pytestmark)]
    assert names
    default = _collect()
    assert not any(n in default for n in names), default[-500:]
    assert f"{len(names)} deselected" in default, default[-500:]
    assert "test_longrun_is_deselected_by_default_and_selected_on_request" in default
    chosen = _collect("-m", "longrun")
    for name in names:
        assert name in chosen, chosen[-500:]
    assert "test_longrun_is_deselected_by_default_and_selected_on_request" not in chosen
