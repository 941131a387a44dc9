"""``align`` and ``reconstruct`` on a Dask cluster (``--scheduler ADDRESS``).

We do not schedule work across machines ourselves: Dask (``dask.distributed``) does, and users
start it where their data is (``dask scheduler`` and ``dask worker`` by hand, dask-jobqueue on a
batch cluster, Kubernetes). It also reruns the tasks of a worker that died on another worker.

Contract with the workers: each has directfusion installed and sees the captures and the output
folder at the paths the client was given (a shared file system). :meth:`Session.check_paths`
asks every worker before any work starts, so a path one worker cannot read is one error line,
not a failed task an hour later. Frames never travel through the client or the scheduler: tasks
read the captures and write the outputs themselves and send back small values (timestamps,
counts, summaries).

Tasks are idempotent, because Dask may run one twice (its worker died after it started): a task
writes only through :mod:`directfusion.io.atomic`, to files named by the input alone (frame
number, capture name), so a rerun rewrites the same bytes; the temporaries of a killed writer are
removed when the capture is finished.

* ``align``: per capture a plan task (:func:`~directfusion.align.batch.start_align`: checks,
  ``config.yaml``, the frames left by an earlier run), chunk tasks of a few frames
  (:func:`~directfusion.align.batch.process_frames`; a sequential recording is cut into at most
  one range per worker thread, each played from its start) and, once its chunks are in, a finish
  task (``frames.txt``, ``capture.yaml``). Same bytes as a local run.
* ``reconstruct``: one task per capture
  (the command's ``reconstruct_one``, handed in). The system runs its own threads, so
  workers should have one thread each (``dask worker --nthreads 1``).

Threads: every task limits OpenCV to one thread, align tasks torch too; Dask's nanny already
starts workers with ``OMP_NUM_THREADS=1`` (and MKL, OpenBLAS), so N worker processes use N
cores, not N².

It lives with the commands because it runs their work (``align``'s frames, ``reconstruct``'s
:func:`~directfusion.cli.reconstruct.reconstruct_one`) elsewhere: library modules below the
commands do not know about it.

``dask`` and ``distributed`` are imported inside the functions that need them (heavy and
optional: only ``--scheduler`` uses them).
"""

from __future__ import annotations

import logging
import math
import os
import threading
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable, Sequence

from directfusion.errors import ClusterError, DirectFusionError
from directfusion.io import open_capture

__all__ = ["Session", "connect", "parse_address"]

log = logging.getLogger(__name__)

ProgressFn = Callable[..., None]
#: frames per align task of a random-access capture (as the local process pool)
CHUNK_FRAMES = 8


def parse_address(address: str) -> tuple[str, Any]:
    """``("local", N)`` for ``local:N``, ``("remote", address)`` for a scheduler address."""
    a = address.strip()
    if a.startswith("local:"):
        n = a[len("local:"):]
        if not n.isdigit() or int(n) < 1:
            raise ClusterError(f"--scheduler {address!r}: local:N needs a number of worker processes N >= 1")
        return "local", int(n)
    if "://" in a or (":" in a and a.rsplit(":", 1)[1].isdigit()):
        return "remote", a
    raise ClusterError(f"--scheduler {address!r}: expected a scheduler address such as tcp://HOST:8786, or local:N")


def connect(address: str, timeout_s: float | None = None) -> "Session":
    """A :class:`Session` on the scheduler at ``address`` (``local:N`` starts a local cluster of N
    worker processes, one thread each). Raises :class:`ClusterError` when it cannot be reached or
    has no worker within ``timeout_s`` (default: Dask's ``distributed.comm.timeouts.connect``,
    e.g. ``DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT=10s``)."""
    kind, value = parse_address(address)
    # dask/distributed are heavy and optional: imported only here, for --scheduler
    import dask
    import distributed

    if timeout_s is None:
        timeout_s = dask.utils.parse_timedelta(dask.config.get("distributed.comm.timeouts.connect"), default="s")

    cluster = None
    try:
        if kind == "local":
            cluster = distributed.LocalCluster(n_workers=value, threads_per_worker=1, processes=True, host="127.0.0.1",
                                               dashboard_address="127.0.0.1:0", silence_logs=logging.ERROR)
            client = distributed.Client(cluster, timeout=f"{timeout_s}s")
        else:
            client = distributed.Client(value, timeout=f"{timeout_s}s")
    except (OSError, TimeoutError) as e:
        if cluster is not None:
            cluster.close()
        raise ClusterError(f"cannot reach the Dask scheduler at {address}: {' '.join(str(e).split()) or type(e).__name__}") from None
    try:
        client.wait_for_workers(1, timeout=timeout_s)
    except (OSError, TimeoutError):
        client.close()
        if cluster is not None:
            cluster.close()
        raise ClusterError(f"the Dask scheduler at {address} has no workers; start `dask worker {address}` "
                           "on the machines that see the data") from None
    return Session(client, cluster, address)


class Session:
    """A connection to a scheduler: checks paths on the workers, runs align and reconstruct tasks."""

    def __init__(self, client, cluster, address: str):
        self.client, self._cluster, self.address = client, cluster, address

    def __enter__(self) -> "Session":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        self.client.close()
        if self._cluster is not None:
            self._cluster.close()

    @property
    def dashboard(self) -> str | None:
        """The scheduler's dashboard address (None when the scheduler runs without one)."""
        try:
            info = self.client.scheduler_info()
        except (OSError, TimeoutError):
            return None
        if "dashboard" not in (info.get("services") or {}):
            return None
        return self.client.dashboard_link

    @property
    def threads(self) -> int:
        """Worker threads in the cluster now (the tasks that can run at once)."""
        return max(1, sum(self.client.nthreads().values()))

    def check_paths(self, readable: Sequence[str | Path], writable: Sequence[str | Path]) -> None:
        """Every worker can read ``readable`` and create/write the folders ``writable``; else one
        :class:`ClusterError` naming the worker, the path and the problem."""
        try:
            answers = self.client.run(_probe, [str(p) for p in readable], [str(p) for p in writable])
        except (OSError, TimeoutError) as e:
            raise ClusterError(f"cannot ask the workers of {self.address} about the paths: {e}") from None
        except Exception as e:  # noqa: BLE001 - a worker without directfusion cannot unpickle the probe
            raise ClusterError(f"the workers of {self.address} cannot run directfusion "
                               f"({type(e).__name__}: {' '.join(str(e).split())}); install it on every worker") from None
        for worker, problem in sorted(answers.items()):
            if problem:
                raise ClusterError(f"worker {worker}: {problem} (workers need the captures and the output folder "
                                   "at the same paths, e.g. on a shared file system)")

    # -- align --------------------------------------------------------------------------------
    def align(self, captures: Sequence[str], outs: Sequence[Path], rig, cfg, progress: ProgressFn | None = None,
              open_options: dict[str, Any] | None = None) -> list:
        """Align each capture into its output folder on the workers. Returns per capture an
        :class:`~directfusion.align.batch.AlignSummary` or, for a capture that failed, its one-line
        reason. ``progress(n, total=frames, **fields)`` is called as frames are done.
        ``open_options`` go to ``open_capture`` with ``rig`` (``fps``, ``depth_scale``)."""
        return _AlignRun(self, list(captures), list(outs), {"rig": rig, **(open_options or {})}, cfg, progress).run()

    # -- reconstruct --------------------------------------------------------------------------
    def reconstruct(self, task: Callable[..., dict[str, Any]], captures: Sequence[str], outs: Sequence[Path],
                    rig: str | None, cfg, arguments: dict[str, Any], max_frames: int | None,
                    progress: ProgressFn | None = None) -> list[dict[str, Any]]:
        """One task per capture: ``task(capture, out, rig, cfg, arguments, max_frames,
        keep_complete=True)`` (the command's per-capture work, ``cli.reconstruct.reconstruct_one``,
        handed in so that this module depends on no command; complete folders kept). Returns its
        result per capture, ``{"state": "failed", "reason": ...}`` for a capture that failed.
        ``progress(1, total=captures, state=...)`` per capture done."""
        from distributed import as_completed

        futs = {self.client.submit(_reconstruct_task, task, c, str(o), rig, cfg, arguments, max_frames, pure=False): k
                for k, (c, o) in enumerate(zip(captures, outs))}
        results: list[dict[str, Any] | None] = [None] * len(captures)
        for fut in as_completed(list(futs)):
            k = futs[fut]
            reason = _failure(fut)
            results[k] = fut.result() if reason is None else {"state": "failed", "out": str(outs[k]), "reason": reason}
            if progress is not None:
                progress(1, total=len(captures), state=results[k]["state"])
        return results  # type: ignore[return-value]


def _failure(fut) -> str | None:
    """None when the task succeeded, else the one-line reason it failed."""
    if fut.status == "finished":
        return None
    from distributed import KilledWorker

    e = fut.exception()
    if isinstance(e, DirectFusionError):
        return str(e)
    if isinstance(e, KilledWorker):
        return "the workers running it died repeatedly (distributed.scheduler.allowed-failures); see the workers' logs"
    return f"internal error on a worker: {type(e).__name__}: {' '.join(str(e).split())}"


@dataclass
class _AlignCapture:
    """The client's record of one capture of an align run."""

    source: str
    out: Path
    job: Any = None
    pending: int = 0
    times: dict = None
    skipped: dict = None
    valid: list = None
    signatures: dict = None  # input signatures of the frames registered now (align's .align-sources)
    result: Any = None


class _AlignRun:
    """Plans, chunks and finishes of every capture, submitted as their inputs arrive."""

    def __init__(self, session: Session, captures: list[str], outs: list[Path], opening: dict[str, Any], cfg,
                 progress: ProgressFn | None):
        self.s, self.opening, self.cfg, self.progress = session, opening, cfg, progress
        self.caps = [_AlignCapture(c, o) for c, o in zip(captures, outs)]
        self.total = 0

    def run(self) -> list:
        from distributed import as_completed

        self.what: dict[Any, tuple[str, int, Any]] = {}
        self.ac = as_completed()
        for k, c in enumerate(self.caps):
            self._submit("plan", k, None, _plan_task, c.source, str(c.out), self.opening, self.cfg)
        for fut in self.ac:
            kind, k, extra = self.what.pop(fut)
            c = self.caps[k]
            if c.result is not None:  # the capture failed already
                continue
            reason = _failure(fut)
            if reason is not None:
                self._fail(k, reason)
                continue
            value = fut.result()
            if kind == "plan":
                self._chunks(k, value)
            elif kind == "chunk":
                self._chunk_done(k, value, extra)
            else:
                c.result = value
        return [c.result for c in self.caps]

    def _submit(self, kind: str, k: int, extra: Any, fn, *args) -> None:
        fut = self.s.client.submit(fn, *args, pure=False)
        self.what[fut] = (kind, k, extra)
        self.ac.add(fut)

    def _fail(self, k: int, reason: str) -> None:
        self.caps[k].result = reason
        for fut, (_, j, _) in list(self.what.items()):
            if j == k:
                fut.cancel()

    def _advance(self, n: int, **fields: Any) -> None:
        if self.progress is not None:
            self.progress(n, total=self.total, **fields)

    def _chunks(self, k: int, job) -> None:
        c = self.caps[k]
        c.job, c.times, c.skipped, c.valid, c.signatures = job, dict(job.kept_times), {}, [], {}
        self.total += job.frames
        self._advance(len(job.kept_times), state="kept")
        if job.random_access:
            size = max(1, min(CHUNK_FRAMES, len(job.todo) // (4 * self.s.threads) or 1))
            ranges = [(job.todo[i:i + size], None, None) for i in range(0, len(job.todo), size)]
        else:  # each range is played from the start of the recording: few ranges
            parts = min(self.s.threads, math.ceil(len(job.todo) / CHUNK_FRAMES)) if job.todo else 1
            bounds = [round(job.frames * p / parts) for p in range(parts + 1)]
            todo = set(job.todo)
            ranges = [([i for i in range(lo, hi) if i in todo], lo, hi) for lo, hi in zip(bounds, bounds[1:]) if hi > lo]
        for indices, lo, hi in ranges:
            c.pending += 1
            self._submit("chunk", k, None, _chunk_task, job, self.opening, indices, lo, hi)
        if not ranges:
            self._finish(k)

    def _chunk_done(self, k: int, results: list, _extra: Any) -> None:
        c = self.caps[k]
        c.pending -= 1
        for idx, status, payload in results:
            if status == "ok":
                ts, dts, v, sig = payload
                c.times[idx] = (ts, dts)
                c.valid.append(v)
                c.signatures[idx] = sig
            elif status == "kept":
                c.times[idx] = tuple(payload)
            else:
                c.skipped[idx] = payload
        self._advance(len(results), state=f"{Path(c.source).name}")
        if c.pending == 0:
            if c.skipped and self.cfg.on_bad_frame == "error":
                idx = min(c.skipped)
                self._fail(k, f"{c.source}: frame {idx}: {c.skipped[idx]} (run with --on-bad-frame skip to skip bad frames)")
                return
            for idx, reason in sorted(c.skipped.items()):
                log.warning("%s: skipping frame %d: %s", c.source, idx, reason)
            self._finish(k)

    def _finish(self, k: int) -> None:
        c = self.caps[k]
        self._submit("finish", k, None, _finish_task, c.job, c.times, c.skipped, c.valid, self.s.threads,
                     c.signatures)


# -- what the workers run -------------------------------------------------------------------------
def _probe(readable: list[str], writable: list[str]) -> str | None:
    """On a worker: the first path it cannot use, with the problem, or None."""
    for p in readable:
        if not os.path.exists(p):
            return f"{p}: not found"
        if not os.access(p, os.R_OK) or (os.path.isdir(p) and not os.access(p, os.X_OK)):
            return f"{p}: not readable (permission denied)"
    for p in writable:
        q = os.path.abspath(p)
        while not os.path.exists(q):  # the nearest folder that exists must let us create the rest
            q = os.path.dirname(q)
        if not os.path.isdir(q):
            return f"{p}: {q} is a file, not a folder"
        if not os.access(q, os.W_OK | os.X_OK):
            return f"{p}: {q} is not writable"
    return None


def _one_thread(torch_too: bool = True) -> None:
    """One OpenCV (and torch) thread per task: the worker processes are the parallelism.

    Reconstruct tasks leave torch's threads alone: the tracker chooses its own, and a different
    count changes float roundings, so the trajectory would not be the local run's.
    """
    import cv2  # heavy: already loaded on a worker that ran a task

    cv2.setNumThreads(1)
    if torch_too:
        import torch  # heavy: already loaded on a worker that ran an align task

        if torch.get_num_threads() != 1:
            torch.set_num_threads(1)


_local = threading.local()  # per worker thread: the capture and registrar of the last align chunk


def _opened(job, opening: dict[str, Any]):
    """The capture and registrar of ``job`` on this worker thread (kept for the next chunk of the same capture)."""
    # the align stage (torch) is imported by the align tasks only: a reconstruct session never loads it
    from directfusion.align.register import DepthRegistrar

    key = (job.source, str(job.out))
    entry = getattr(_local, "align", None)
    if entry is None or entry[0] != key:
        if entry is not None:
            entry[1].close()
        capture = open_capture(job.source, **opening)
        registrar = DepthRegistrar(job.rig, replace(job.config.register, threads=1))  # one process per core already
        entry = _local.align = (key, capture, registrar)
    return entry[1], entry[2]


def _plan_task(source: str, out: str, opening: dict[str, Any], cfg):
    from directfusion.align.batch import start_align  # torch: in the align tasks only (see _opened)

    _one_thread()
    with open_capture(source, **opening) as capture:
        return start_align(capture, Path(out), opening["rig"] or capture.rig, cfg)


def _chunk_task(job, opening: dict[str, Any], indices: list[int], lo: int | None, hi: int | None) -> list:
    from directfusion.align.batch import process_frames  # torch: in the align tasks only (see _opened)

    _one_thread()
    capture, registrar = _opened(job, opening)
    if job.random_access:
        return process_frames(job, capture, indices, registrar=registrar)
    return process_frames(job, capture, indices, lo=lo, hi=hi, registrar=registrar)


def _finish_task(job, times: dict, skipped: dict, valid: list, workers: int, signatures: dict):
    from directfusion.align.batch import finish_align  # torch: in the align tasks only (see _opened)

    return finish_align(job, times, skipped, valid, workers, signatures=signatures)


def _reconstruct_task(task, capture: str, out: str, rig: str | None, cfg, arguments: dict[str, Any],
                      max_frames: int | None):
    _one_thread(torch_too=False)
    return task(capture, out, rig, cfg, arguments, max_frames, keep_complete=True)
