"""Registration's front door: its config, the rig check, the registrar and the cached per-frame call."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from directfusion.align.register import AlignError, DepthRegistrar, RegisterConfig, check_rig, register_depth
from directfusion.config import ConfigError
from directfusion.rig import load_rig


@pytest.fixture(scope="module")
def rig():
    return load_rig("d415-paper")


def test_register_config_declares_its_choices():
    assert RegisterConfig() == RegisterConfig(method="w-matrix", splat="auto", exact_z=False, threads=0)
    with pytest.raises(ConfigError, match=r"^method: expected one of w-matrix, exact, got 'bilinear'$"):
        RegisterConfig(method="bilinear")
    with pytest.raises(ConfigError, match=r"^splat: expected one of"):
        RegisterConfig(splat="big")
    with pytest.raises(ConfigError, match=r"^threads: expected an integer >= 0, got -1$"):
        RegisterConfig(threads=-1)


def test_check_rig_refuses_a_rig_already_on_the_colour_grid(rig):
    check_rig(rig)
    with pytest.raises(AlignError, match=r"^my\.yaml: rig has no colour camera apart from its depth camera"):
        check_rig(load_rig("tum-fr1"), "my.yaml")


def test_register_depth_checks_shapes_and_rigs(rig):
    with pytest.raises(AlignError, match="depth camera 'left' is 640x480"):
        register_depth(np.zeros((240, 320), np.uint16), rig)
    with pytest.raises(AlignError, match="uint16"):
        register_depth(np.zeros((480, 640), np.float32), rig)
    with pytest.raises(AlignError, match=r"\(H, W\) or \(B, H, W\)"):
        register_depth(np.zeros((2, 2, 480, 640), np.uint16), rig)
    with pytest.raises(AlignError, match="nothing to align"):
        register_depth(np.zeros((480, 640), np.uint16), load_rig("tum-fr1"))
    with pytest.raises(ConfigError, match="method: expected one of w-matrix, exact, got 'bilinear'"):
        register_depth(np.zeros((480, 640), np.uint16), rig, method="bilinear")
    batch = np.stack([np.full((480, 640), 1000, np.uint16)] * 2)
    out = register_depth(batch, rig)
    assert out.shape == (2, 480, 640) and np.array_equal(out[0], out[1])


def test_registrar_reports_its_method_and_overrides_apply(rig):
    ex = DepthRegistrar(rig, RegisterConfig(method="exact"))
    assert ex.method == "exact" and ex.splat is None and ex.W is None and ex.W_inv is None
    wm = DepthRegistrar(rig, RegisterConfig(method="exact"), method="w-matrix", splat="footprint")
    assert wm.method == "w-matrix" and wm.splat == "footprint"
    assert np.allclose(wm.W @ wm.W_inv, np.eye(4), atol=1e-12)
    assert wm.config.method == "w-matrix"


def test_register_depth_equals_a_registrar_and_reuses_it_per_thread(rig, monkeypatch):
    d = np.full(rig.depth.shape, 1500, np.uint16)
    d[100:200, 100:300] = 800
    for method in ("exact", "w-matrix"):
        np.testing.assert_array_equal(register_depth(d, rig, method), DepthRegistrar(rig, method=method)(d))
    built = []
    real_init = DepthRegistrar.__init__

    def counting_init(self, *a, **k):
        built.append(threading.get_ident())
        real_init(self, *a, **k)

    monkeypatch.setattr(DepthRegistrar, "__init__", counting_init)
    fresh = load_rig("d415-paper")  # a rig object the cache has not seen
    register_depth(d, fresh, "exact")
    register_depth(d, fresh, "exact")
    assert len(built) == 1  # cached per rig object and options
    register_depth(d, fresh, "exact", threads=2)
    assert len(built) == 2  # other options, another registrar
    t = threading.Thread(target=register_depth, args=(d, fresh, "exact"))
    t.start()
    t.join()
    assert len(built) == 3  # another thread, another registrar (they are not thread-safe)
