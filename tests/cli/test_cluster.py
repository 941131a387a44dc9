"""``--scheduler``: align and reconstruct on a real Dask cluster (the ``dask scheduler`` and
``dask worker`` command-line tools on 127.0.0.1), same bytes as local runs, resume, faults."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from clitools import align_sources_identity, assert_clean_error, listing
from conftest import ROOT, data_path

pytest.importorskip("distributed")

# every test here starts fresh processes (CLI runs, a Dask scheduler and workers): tens of seconds
slow = pytest.mark.slow

DASK = Path(sys.executable).with_name("dask")
# one thread per worker process, as the nanny would set (the workers here run without one)
ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}


class DaskProcesses:
    """A ``dask scheduler`` and ``workers`` ``dask worker`` processes (no nanny: killing one kills the worker)."""

    def __init__(self, folder: Path, workers: int = 2):
        self.folder = folder
        folder.mkdir(parents=True, exist_ok=True)
        self.env = {**os.environ, **ONE_THREAD, "PYTHONPATH": str(ROOT)}
        self.logs = []
        sched_file = folder / "scheduler.json"
        self.scheduler = self._start("scheduler", [str(DASK), "scheduler", "--host", "127.0.0.1", "--port", "0",
                                                   "--dashboard-address", "127.0.0.1:0", "--scheduler-file", str(sched_file)])
        deadline = time.monotonic() + 60
        while not sched_file.exists():
            if time.monotonic() > deadline or self.scheduler.poll() is not None:
                self.close()
                raise RuntimeError(f"dask scheduler did not start: {self.log('scheduler')}")
            time.sleep(0.1)
        time.sleep(0.2)  # the file is written whole, but give it a moment
        self.address = json.loads(sched_file.read_text())["address"]
        self.workers = [self._start(f"worker{k}", [str(DASK), "worker", self.address, "--nthreads", "1", "--no-nanny",
                                                   "--host", "127.0.0.1", "--name", f"w{k}", "--death-timeout", "60",
                                                   "--local-directory", str(folder / f"w{k}")])
                        for k in range(workers)]
        from distributed import Client

        self.client = Client(self.address, timeout="30s")
        self.client.wait_for_workers(workers, timeout=120)

    def _start(self, name: str, cmd: list[str]) -> subprocess.Popen:
        log = open(self.folder / f"{name}.log", "w")
        self.logs.append(log)
        return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=self.env, cwd=self.folder)

    def log(self, name: str) -> str:
        return (self.folder / f"{name}.log").read_text()[-2000:]

    def pids(self) -> dict[str, int]:
        return self.client.run(os.getpid)

    def close(self) -> None:
        if getattr(self, "client", None) is not None:
            self.client.close()
        for p in [*getattr(self, "workers", []), self.scheduler]:
            if p.poll() is None:
                p.terminate()
        for p in [*getattr(self, "workers", []), self.scheduler]:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for log in self.logs:
            log.close()


@pytest.fixture(scope="module")
def dask_cluster(tmp_path_factory):
    c = DaskProcesses(tmp_path_factory.mktemp("dask"))
    yield c
    c.close()


def run_cli(*args, env=None, **kw) -> subprocess.CompletedProcess:
    """``directfusion ARGS`` in a fresh process (as a user runs it)."""
    e = {**os.environ, "PYTHONPATH": str(ROOT), "DIRECTFUSION_NO_PROGRESS": "1", **(env or {})}
    return subprocess.run([sys.executable, "-m", "directfusion", *map(str, args)], capture_output=True, text=True,
                          env=e, timeout=600, **kw)


class Result:
    def __init__(self, p):
        self.code, self.stdout, self.stderr = p.returncode, p.stdout, p.stderr


def checksums(folder: Path) -> dict[str, str]:
    """Every file under ``folder`` (relative) -> SHA-256; config.yaml without its creation time,
    ``.align-sources`` without the file-system facts (inode, mtime, ...) it records for a cheap
    resume, which no two runs share: its index, content hash and timestamps columns."""
    out = {}
    for p in sorted(folder.rglob("*")):
        if not p.is_file():
            continue
        data = p.read_bytes()
        if p.name == "config.yaml":
            doc = yaml.safe_load(data)
            doc.pop("created", None)
            data = yaml.safe_dump(doc).encode()
        elif p.name == ".align-sources":
            data = align_sources_identity(data)
        out[str(p.relative_to(folder))] = hashlib.sha256(data).hexdigest()
    return out


def temporaries(folder: Path) -> list[str]:
    return [str(p) for p in folder.rglob(".tmp-*")]


# -- captures -------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def align_inputs(tmp_path_factory):
    """Two D415 capture folders (random access) and a software-device recording (sequential)."""
    from directfusion.fixtures import SyntheticCapture
    from directfusion.fixtures.captures import write_room_capture
    from directfusion.fixtures.realsense import write_rig_recording

    d = tmp_path_factory.mktemp("align-in")
    caps = [write_room_capture(d / f"room{k}", form="d415", frames=10, seed=20 + k, noise=True) for k in range(2)]
    syn = SyntheticCapture(seed=7, form="d415", frames=9, noise=True)
    rec = write_rig_recording(d / "rec.db3", [syn.frame(i) for i in range(len(syn))], syn.rig)
    return [*caps, rec]


def _registered(seed: int, n: int):
    from directfusion.fixtures import SyntheticCapture
    from directfusion.io.trajectory import Trajectory

    gt = SyntheticCapture(seed=seed, form="registered", frames=300).groundtruth
    return SyntheticCapture(seed=seed, form="registered", trajectory=Trajectory(gt.timestamps[:n], gt.poses[:n]))


@pytest.fixture(scope="module")
def recon_inputs(tmp_path_factory):
    """Four small registered captures and, reconstructed one by one without Dask, their outputs."""
    from directfusion.fixtures import write_synthetic_capture

    d = tmp_path_factory.mktemp("recon-in")
    caps = [write_synthetic_capture(_registered(k, 30), d / f"scene{k}") for k in range(4)]
    refs = []
    for c in caps:
        r = run_cli("reconstruct", c, "-o", d / "ref" / c.name)
        assert r.returncode == 0, r.stderr
        refs.append(d / "ref" / c.name)
    return caps, refs


@pytest.fixture(scope="module")
def align_reference(align_inputs, tmp_path_factory):
    """``align_inputs`` aligned without Dask, and the checksums of that output."""
    local = tmp_path_factory.mktemp("align-ref") / "local"
    r = run_cli("align", *align_inputs, "-o", local)
    assert r.returncode == 0, r.stderr
    return local, checksums(local)


def _kill_a_busy_worker(cluster: "DaskProcesses", proc: subprocess.Popen, task: str, started) -> str | None:
    """SIGKILL a worker while it runs a task whose key holds ``task``, once ``started()`` is true
    (outputs are being written); the worker's address, or None if none was seen busy in time."""
    pids = cluster.pids()
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None:
        busy = [w for w, keys in cluster.client.processing().items() if any(task in k for k in keys)]
        if busy and started():
            os.kill(pids[busy[0]], signal.SIGKILL)
            return busy[0]
        time.sleep(0.05)
    return None


# -- nothing of Dask without --scheduler ------------------------------------------------------------
@slow
def test_without_scheduler_nothing_of_dask_is_imported(align_inputs, recon_inputs, tmp_path):
    caps, _ = recon_inputs
    code = (
        "import sys\n"
        "from directfusion.cli.app import main\n"
        f"assert main(['align', {str(align_inputs[0])!r}, '-o', {str(tmp_path / 'a')!r}, '--workers', '1']) == 0\n"
        f"assert main(['reconstruct', {str(caps[0])!r}, {str(caps[1])!r}, '-o', {str(tmp_path / 'r')!r}, '--no-map']) == 0\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('dask', 'distributed'))\n"
        "print('DASK:', bad)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600,
                       env={**os.environ, "PYTHONPATH": str(ROOT), "DIRECTFUSION_NO_PROGRESS": "1"})
    assert r.returncode == 0, r.stderr
    assert "DASK: []" in r.stdout, r.stdout


# -- align --------------------------------------------------------------------------------------
@slow
def test_align_on_the_cluster_is_byte_identical_to_a_local_run_and_resumes(dask_cluster, align_inputs, align_reference,
                                                                          tmp_path):
    remote = tmp_path / "remote"
    r = run_cli("align", *align_inputs, "-o", remote, "--scheduler", dask_cluster.address)
    assert r.returncode == 0, r.stderr
    assert "dashboard http://127.0.0.1:" in r.stderr
    ref = align_reference[1]
    assert len([k for k in ref if k.endswith(".png")]) == 2 * (10 + 10 + 9)
    assert checksums(remote) == ref
    assert temporaries(remote) == []

    # a rerun keeps every frame and rewrites the same index
    r = run_cli("align", *align_inputs, "-o", remote, "--scheduler", dask_cluster.address)
    assert r.returncode == 0, r.stderr
    rows = [ln for ln in r.stdout.splitlines() if "room0" in ln or "rec" in ln]
    assert rows and all(" 0 " in ln for ln in rows), r.stdout  # "registered now" is 0
    assert checksums(remote) == ref

    # frames lost or half-written (as by a killed run) are redone: the same bytes again
    (remote / "room1" / "depth" / "000004.png").unlink()
    (remote / "rec" / "color" / "000002.png").write_bytes(b"\x89PNG\r\n\x1a\n")
    (remote / "room0" / "capture.yaml").unlink()
    r = run_cli("align", *align_inputs, "-o", remote, "--scheduler", dask_cluster.address)
    assert r.returncode == 0, r.stderr
    assert checksums(remote) == ref


@slow
def test_align_survives_a_worker_killed_mid_run(align_inputs, align_reference, tmp_path):
    """Two workers align three captures; one is SIGKILLed while it registers frames: its tasks
    are rerun on the other, and the output is the local run's bytes, without temporaries."""
    cluster = DaskProcesses(tmp_path / "dask")
    try:
        out = tmp_path / "out"
        proc = subprocess.Popen([sys.executable, "-m", "directfusion", "align", *map(str, align_inputs), "-o", str(out),
                                 "--scheduler", cluster.address], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True, env={**os.environ, "PYTHONPATH": str(ROOT), "DIRECTFUSION_NO_PROGRESS": "1"})
        victim = _kill_a_busy_worker(cluster, proc, "_chunk_task", lambda: any(out.glob("*/depth/*.png")))
        stdout, stderr = proc.communicate(timeout=600)
        assert victim is not None, "no align chunk was seen running"
        assert proc.returncode == 0, (stdout, stderr)
        assert len(cluster.client.nthreads()) == 1
        assert checksums(out) == align_reference[1]
        assert temporaries(out) == []
    finally:
        cluster.close()


@slow
def test_align_on_the_cluster_of_the_d435_bag_is_byte_identical(dask_cluster, tmp_path):
    """A real .bag read on a worker, with the exact method (pyrealsense2's align in the worker
    process). The default w-matrix method on the cluster is the synthetic captures' case above."""
    bag = data_path("realsense_d435_bag", "unit-tests", "resources", "single_depth_color_640x480.bag")
    a, b = tmp_path / "local", tmp_path / "remote"
    assert run_cli("align", bag, "-o", a, "-m", "exact").returncode == 0
    r = run_cli("align", bag, "-o", b, "-m", "exact", "--scheduler", dask_cluster.address)
    assert r.returncode == 0, r.stderr
    assert checksums(a) == checksums(b) and any(k.startswith("depth/") for k in checksums(a))


@slow
def test_a_bad_capture_fails_alone(dask_cluster, align_inputs, recon_inputs, tmp_path):
    bogus = tmp_path / "bogus.bag"
    bogus.write_bytes(b"not a recording" * 100)
    out = tmp_path / "out"
    r = run_cli("align", align_inputs[0], bogus, "-o", out, "--scheduler", dask_cluster.address)
    assert r.returncode == 1, (r.stdout, r.stderr)
    assert "failed:" in r.stdout and "not a readable RealSense recording" in r.stdout, r.stdout
    assert "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines()[-1] == "error: 1 of 2 captures failed (see the summary)"
    ref = tmp_path / "ref"
    assert run_cli("align", align_inputs[0], "-o", ref).returncode == 0
    assert checksums(out / "room0") == checksums(ref)

    # reconstruct: a raw D415 capture (depth not registered) fails alone, the other is done
    caps, refs = recon_inputs
    out = tmp_path / "recon"
    r = run_cli("reconstruct", caps[0], align_inputs[0], "-o", out, "--scheduler", dask_cluster.address)
    assert r.returncode == 1, (r.stdout, r.stderr)
    assert "failed:" in r.stdout and "not registered" in r.stdout, r.stdout
    assert "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines()[-1] == "error: 1 of 2 captures failed (see the summary)"
    assert _trajectories(out / caps[0].name) == _trajectories(refs[0])
    assert not (out / "room0").exists()


@slow
def test_unreachable_scheduler_and_paths_the_workers_cannot_see_are_one_line_errors(dask_cluster, align_inputs, tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "out"
    r = Result(run_cli("align", align_inputs[0], "-o", out, "--scheduler", f"tcp://127.0.0.1:{port}",
                       env={"DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT": "2s"}))
    assert_clean_error(r, "cannot reach the Dask scheduler", f"127.0.0.1:{port}")
    r = Result(run_cli("align", tmp_path / "missing", "-o", out, "--scheduler", dask_cluster.address))
    assert_clean_error(r, "worker tcp://127.0.0.1", "missing: not found")
    (tmp_path / "file").write_text("x")
    r = Result(run_cli("reconstruct", align_inputs[0], "-o", tmp_path / "file" / "out", "--scheduler", dask_cluster.address))
    assert_clean_error(r, "is a file, not a folder")
    r = Result(run_cli("align", align_inputs[0], "-o", out, "--scheduler", "local:zero"))
    assert_clean_error(r, "local:N")
    assert listing(tmp_path) == ["file"]


# -- reconstruct ----------------------------------------------------------------------------------
def _trajectories(folder: Path) -> bytes:
    return (folder / "trajectory.tum").read_bytes()


@slow
def test_reconstruct_of_several_captures_locally_fails_alone_and_keeps_complete_ones(recon_inputs, align_inputs, tmp_path):
    caps, refs = recon_inputs
    out = tmp_path / "out"
    # a raw D415 capture is refused (depth not registered): it fails alone
    r = run_cli("reconstruct", caps[0], align_inputs[0], caps[1], "-o", out)
    assert r.returncode == 1, r.stderr
    assert "failed:" in r.stdout and "not registered" in r.stdout, r.stdout
    for k in (0, 1):
        assert _trajectories(out / caps[k].name) == _trajectories(refs[k])
    assert not (out / "room0").exists()
    before = {k: (out / caps[k].name / "trajectory.tum").stat().st_mtime_ns for k in (0, 1)}
    r = run_cli("reconstruct", caps[0], caps[1], "-o", out)
    assert r.returncode == 0, r.stderr
    assert r.stdout.count("kept (complete earlier run)") == 2, r.stdout
    assert {k: (out / caps[k].name / "trajectory.tum").stat().st_mtime_ns for k in (0, 1)} == before


@slow
def test_reconstruct_survives_a_worker_killed_mid_run(recon_inputs, tmp_path):
    """Four captures on two workers; one worker is SIGKILLed while it reconstructs: its task is
    rerun on the other, and every output equals the local run's."""
    caps, refs = recon_inputs
    cluster = DaskProcesses(tmp_path / "dask")
    try:
        out = tmp_path / "out"
        e = {**os.environ, "PYTHONPATH": str(ROOT), "DIRECTFUSION_NO_PROGRESS": "1"}
        proc = subprocess.Popen([sys.executable, "-m", "directfusion", "reconstruct", *map(str, caps), "-o", str(out),
                                 "--scheduler", cluster.address], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True, env=e)
        # inside a reconstruction: its output folder exists (each takes several seconds)
        victim = _kill_a_busy_worker(cluster, proc, "reconstruct", lambda: any((out / c.name).exists() for c in caps))
        stdout, stderr = proc.communicate(timeout=600)
        assert victim is not None, "no reconstruct task was seen running"
        assert proc.returncode == 0, (stdout, stderr)
        assert len(cluster.client.nthreads()) == 1  # the victim is gone; the other worker did the rest
        for c, ref in zip(caps, refs):
            assert _trajectories(out / c.name) == _trajectories(ref), c.name
            assert sorted(p.name for p in (out / c.name).iterdir()) == sorted(p.name for p in ref.iterdir())
            assert (out / c.name / "keyframes.tum").read_bytes() == (ref / "keyframes.tum").read_bytes()
        assert temporaries(out) == []
        # a rerun keeps all four
        r = run_cli("reconstruct", *caps, "-o", out, "--scheduler", cluster.address)
        assert r.returncode == 0 and r.stdout.count("kept (complete earlier run)") == 4, r.stdout
    finally:
        cluster.close()
