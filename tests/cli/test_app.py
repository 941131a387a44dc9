"""directfusion.cli.app: what the entry point adds around every command."""

import logging
import subprocess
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


def _entry(tmp_path, prelude: str, *argv: str):
    code = (f"import sys\n{prelude}\nfrom directfusion.cli import app\n"
            f"sys.argv = ['directfusion', *{list(argv)!r}]\napp.entry()\n")
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=120)


def test_entry_ends_the_process_with_the_exit_code_handlers_run_and_output_flushed(tmp_path):
    prelude = "import atexit, numba\natexit.register(lambda: print('handler ran', flush=True))"
    out = _entry(tmp_path, prelude, "--version")
    assert out.returncode == 0 and "directfusion" in out.stdout and "handler ran" in out.stdout
    out = _entry(tmp_path, prelude, "info", str(tmp_path / "missing"))
    assert out.returncode == 1 and "error:" in out.stderr and "handler ran" in out.stdout


def test_entry_waits_for_what_still_runs(tmp_path):
    prelude = ("import numba, threading, time\n"
               "threading.Thread(target=lambda: (time.sleep(0.5), print('thread finished', flush=True))).start()")
    out = _entry(tmp_path, prelude, "--version")
    assert out.returncode == 0 and "thread finished" in out.stdout
