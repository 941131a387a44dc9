"""Scaling of ``align`` on a Dask cluster: 4 captures on 1 and 2 worker processes of a local
cluster, beside the local ``--workers`` path, on the same captures in the same run.

    .venv/bin/python bench/scale.py [--frames 48] [--reps 3] [--method w-matrix]

Captures: 4 synthetic D415 capture folders (640x480, noisy depth, ``--frames`` frames each).
Every run is a fresh process that aligns all 4 into a new folder (decode + register + encode +
write, as ``directfusion align C1 C2 C3 C4 -o OUT``):

* ``local --workers N``: ``align_capture`` per capture with a pool of N processes (the path
  without ``--scheduler``; the pool starts once per capture, as in the CLI);
* ``dask local:N``: a :class:`~directfusion.cli.cluster.Session` on a local cluster of N worker
  processes (one thread each). The cluster's start-up and the workers' first import of
  directfusion are reported apart and not timed: a cluster serves many runs.

Runs take turns (``--reps`` rounds of every variant) so that load from other processes hits them
alike; the best round of each is reported (the least disturbed), with the median beside it.
Outputs of every run are checked byte-identical to the first local run (config.yaml aside).

The last line is one JSON object: ``ours_ms`` = wall ms per frame on 2 Dask workers,
``anchor_ms`` = the same for the local path with ``--workers 2``, ``ratio`` = ours / anchor;
``scaling_2_over_1`` = frames/s of 2 Dask workers over 1 (the issue's criterion: >= 1.6 on 2
cores), the frames/s of each variant, the CPU milliseconds per frame of all the run's processes
(median round; for Dask the workers, the client and the scheduler, not the idle nannies) and the
load average before and after.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from results import emit  # bench/results.py: RESULTS.md and the JSON line

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

_RUN = r"""
import json, os, sys, time
from pathlib import Path
kind, n, method, out = sys.argv[1], int(sys.argv[2]), sys.argv[3], Path(sys.argv[4])
caps = sys.argv[5:]
from directfusion.align import AlignConfig, RegisterConfig, align_capture
cfg = AlignConfig(register=RegisterConfig(method=method), workers=n)
outs = [out / Path(c).name for c in caps]
res = {}

def cpu():  # user + system seconds of this process and of its children that ended (pool workers)
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system

if kind == "local":
    t, c0 = time.perf_counter(), cpu()
    for c, o in zip(caps, outs):
        align_capture(c, o, config=cfg)
    res["seconds"], res["cpu_s"] = time.perf_counter() - t, cpu() - c0
else:
    from directfusion.cli import cluster
    t = time.perf_counter()
    with cluster.connect(f"local:{n}") as s:
        s.client.run(lambda: __import__("directfusion.align.batch") and __import__("directfusion.cli.cluster"))
        res["startup_s"] = time.perf_counter() - t
        s.check_paths(caps, outs)
        w0, c0 = s.client.run(cpu), cpu()  # the workers, and this process (client and scheduler)
        t = time.perf_counter()
        got = s.align(caps, outs, None, cfg)
        res["seconds"] = time.perf_counter() - t
        w1 = s.client.run(cpu)
        res["cpu_s"] = cpu() - c0 + sum(w1[w] - w0[w] for w in w1)
    bad = [g for g in got if isinstance(g, str)]
    if bad:
        raise SystemExit("failed: " + bad[0])
print(json.dumps(res))
"""


def _outputs(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file() and p.name != "config.yaml"}


def _autogroup() -> bool:
    """The kernel shares CPU time fairly between sessions rather than between processes."""
    try:
        return Path("/proc/sys/kernel/sched_autogroup_enabled").read_text().strip() == "1"
    except OSError:
        return False


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=48, help="frames per capture (4 captures)")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--method", default="w-matrix")
    a = ap.parse_args()

    from directfusion.fixtures.captures import write_room_capture

    load_before = os.getloadavg()
    tmp = Path(tempfile.mkdtemp(prefix="df-bench-scale-"))
    variants = [("local", 1), ("local", 2), ("dask", 1), ("dask", 2)]
    times: dict[str, list[float]] = {f"{k} {n}": [] for k, n in variants}
    cpu: dict[str, list[float]] = {f"{k} {n}": [] for k, n in variants}
    startup: dict[str, list[float]] = {}
    try:
        caps = [str(write_room_capture(tmp / "in" / f"room{k}", form="d415", frames=a.frames, seed=10 + k, noise=True))
                for k in range(4)]
        frames = 4 * a.frames
        env = {**os.environ, "PYTHONPATH": str(ROOT), "DIRECTFUSION_NO_PROGRESS": "1"}
        reference = None
        for rep in range(a.reps):
            for kind, n in variants if rep % 2 == 0 else variants[::-1]:
                out = tmp / f"out-{kind}-{n}-{rep}"
                r = subprocess.run([sys.executable, "-c", _RUN, kind, str(n), a.method, str(out), *caps],
                                   capture_output=True, text=True, env=env, timeout=1800)
                if r.returncode != 0:
                    raise SystemExit(f"{kind} {n} failed: {r.stderr.strip().splitlines()[-3:]}")
                m = json.loads(r.stdout.strip().splitlines()[-1])
                times[f"{kind} {n}"].append(m["seconds"])
                cpu[f"{kind} {n}"].append(m["cpu_s"])
                if "startup_s" in m:
                    startup.setdefault(f"{kind} {n}", []).append(m["startup_s"])
                got = _outputs(out)
                if reference is None:
                    reference = got
                elif got != reference:
                    raise SystemExit(f"{kind} {n}: outputs differ from the first run")
                shutil.rmtree(out, ignore_errors=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    load_after = os.getloadavg()

    def fps(key: str, best: bool = True) -> float:
        v = sorted(times[key])
        return frames / (v[0] if best else v[len(v) // 2])

    def cpu_ms(key: str) -> float:  # median CPU milliseconds per frame (all processes of the run)
        v = sorted(cpu[key])
        return 1e3 * v[len(v) // 2] / frames

    autogroup = _autogroup()
    print(f"align, 4 synthetic D415 captures x {a.frames} frames (640x480), method {a.method}, {os.cpu_count()} CPUs, "
          f"best and median of {a.reps} rounds; load average {load_before[0]:.2f} before, {load_after[0]:.2f} after")
    if autogroup and max(load_before[0], load_after[0]) > (os.cpu_count() or 1):
        print("note: the kernel shares the CPUs between sessions (sched_autogroup) and other sessions were busy: "
              "this run got its session's share whatever its number of processes, so frames/s of 2 workers "
              "cannot exceed 1 worker's by much here; CPU ms per frame shows what the extra worker costs")
    print(f"{'variant':28s} {'frames/s best':>14s} {'median':>8s} {'ms/frame':>9s} {'CPU ms/frame':>13s}  start-up (not timed)")
    names = {"local 1": "local --workers 1", "local 2": "local --workers 2", "dask 1": "dask local:1", "dask 2": "dask local:2"}
    for key, name in names.items():
        su = f"{min(startup[key]):.1f} s" if key in startup else "-"
        print(f"{name:28s} {fps(key):14.2f} {fps(key, best=False):8.2f} {1e3 / fps(key):9.2f} {cpu_ms(key):13.2f}  {su}")
    scaling = fps("dask 2") / fps("dask 1")
    print(f"dask: 2 workers / 1 worker = {scaling:.2f}x frames/s (median rounds {fps('dask 2', False) / fps('dask 1', False):.2f}x), "
          f"{cpu_ms('dask 2') / cpu_ms('dask 1'):.2f}x CPU per frame; dask local:2 / local --workers 2 = {fps('dask 2') / fps('local 2'):.2f}x")
    summary = {
        "ours_ms": 1e3 / fps("dask 2"), "anchor_ms": 1e3 / fps("local 2"), "ratio": fps("local 2") / fps("dask 2"),
        "scaling_2_over_1": scaling, "scaling_2_over_1_median": fps("dask 2", False) / fps("dask 1", False),
        "fps": {names[k]: fps(k) for k in names}, "fps_median": {names[k]: fps(k, False) for k in names},
        "cpu_ms_per_frame": {names[k]: cpu_ms(k) for k in names},
        "frames": frames, "method": a.method, "cpus": os.cpu_count(), "sched_autogroup": autogroup,
        "load_average_before": load_before[0], "load_average_after": load_after[0],
    }
    emit("scale", summary)


if __name__ == "__main__":
    main()
