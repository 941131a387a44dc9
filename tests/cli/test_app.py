"""directfusion.cli.app: what the entry point adds around every command."""

import logging
import sys
import types

from directfusion.cli import app


def test_a_run_that_compiled_kernels_says_so(monkeypatch, caplog):
    fake = types.SimpleNamespace(compiled=lambda: {"directfusion.slam.align.step": 1.5, "x.y": 0.5})
    monkeypatch.setitem(sys.modules, "directfusion.jit", fake)
    with caplog.at_level(logging.INFO, logger="directfusion.cli.app"):
        assert app.main(["--version"]) == 0
    assert "compiled 2 kernels in 2.0 s" in caplog.text


def test_a_run_without_kernels_says_nothing(monkeypatch, caplog):
    monkeypatch.delitem(sys.modules, "directfusion.jit", raising=False)
    with caplog.at_level(logging.INFO, logger="directfusion.cli.app"):
        assert app.main(["--version"]) == 0
    assert "compiled" not in caplog.text
