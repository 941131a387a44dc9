"""What one ``reconstruct`` run measured, gathered for ``stats.json`` (:mod:`directfusion.io.stats`).

:class:`RunStatistics` clocks the run (wall and process CPU from the first read) and, at the end,
reads what each part counted itself (the reader's decode times, each worker's CPU and busy time,
the map feeder's waits and corrections, local mapping's and loop closing's per-keyframe times,
the graph's optimisations) into the ``summary`` mapping and the sections of the one layout.
"""

from __future__ import annotations

import time

import numpy as np

from directfusion.slam.tracker import LOST, OK, WEAK
from directfusion.surfel.pipeline import peak_rss_mib

__all__ = ["RunStatistics", "distribution"]


def distribution(ms) -> dict:
    """``n``, median, p95, max (ms) and total (s) of per-item times in ms."""
    a = np.asarray(ms, np.float64)
    if not len(a):
        return {"n": 0}
    return {"n": int(len(a)), "median_ms": float(np.median(a)), "p95_ms": float(np.percentile(a, 95)),
            "max_ms": float(a.max()), "total_s": float(a.sum() / 1e3)}


class RunStatistics:
    """Clocks one run and gathers its figures (module docstring)."""

    def __init__(self) -> None:
        self._t0 = self._cpu0 = None
        self.track_wall_s = self.track_cpu_s = 0.0

    def start(self) -> None:
        self._t0, self._cpu0 = time.perf_counter(), time.process_time()

    def tracking(self, wall_s: float, cpu_s: float) -> None:
        """The tracking thread's own times (it is the calling thread)."""
        self.track_wall_s, self.track_cpu_s = wall_s, cpu_s

    def wall_s(self) -> float:
        return time.perf_counter() - self._t0 if self._t0 is not None else 0.0

    def collect(self, run, fusion) -> dict:
        """``{"summary": ..., sections...}`` of ``run`` (a :class:`~directfusion.slam.system.Reconstruction`
        at its end, or when it failed); ``fusion`` its map's result (None without a map)."""
        wall = self.wall_s()
        cpu = time.process_time() - self._cpu0 if self._cpu0 is not None else 0.0
        reader, graph, closer, feeder = run.reader, run.graph, run.closer, run.feeder
        workers = {"local_mapping": run.mapping_thread, "loop_closing": run.loop_thread, "dense_map": run.map_thread}
        fr = run.frames
        states = [f.state for f in fr]
        opt = graph.log
        threads: dict[str, dict] = {"reader": {"cpu_s": reader.cpu_s},
                                    "tracking": {"cpu_s": self.track_cpu_s, "wall_s": self.track_wall_s}}
        for name, w in workers.items():
            threads[name] = {"cpu_s": w.cpu_s if w is not None else 0.0, "busy_s": w.busy_s if w is not None else 0.0}
        if feeder is not None:
            threads["dense_map"]["waiting_for_backend_s"] = feeder.wait_s
        named = sum(t["cpu_s"] for t in threads.values())
        threads["other"] = {"cpu_s": max(cpu - named, 0.0),
                            "note": "OpenCV/numpy helper threads, surfel measurement worker, final steps"}
        corrections = feeder.corrections if feeder is not None else []
        summ = {
            "frames_in_capture": reader.count,
            "frames": len(fr),
            "dropped_realtime": len(reader.dropped),
            "skipped_unreadable": len(reader.skipped),
            "keyframes": len(graph),
            "ok": states.count(OK), "weak": states.count(WEAK), "lost": states.count(LOST),
            "relocalised": sum(f.relocalised for f in fr),
            "fused": sum(f.fused for f in fr),
            "map_dropped_realtime": run.map_dropped,
            "backend_skipped_realtime": run.backend_skipped,
            "loop_closures": len(closer.closures),
            "wall_s": wall,
            "fps": len(fr) / max(wall, 1e-9),
            "cpu_s": cpu,
            "cpu_per_wall": cpu / max(wall, 1e-9),
            "peak_rss_mib": peak_rss_mib(),
        }
        if fusion is not None:
            counts = fusion.map.counts()
            summ.update({"surfels_exported": len(fusion.cloud), "surfels": counts["surfels"], "stable": counts["stable"],
                         "map_bytes": counts["bytes"]})
        return {
            "summary": summ,
            "threads": threads,
            "stages": {
                "decode": distribution(reader.decode_ms),
                "prepare": distribution([f.prepare_ms for f in fr]),
                "track": distribution([f.track_ms for f in fr]),
                "fuse": distribution([f.fuse_ms for f in fr if f.fused]),
                "local_mapping": distribution([s["ms"] for s in run.mapper.stats]),
                "loop_closing": distribution([s["ms"] for s in closer.stats]),
                "optimisation_local": distribution([o["ms"] for o in opt if o["kind"] == "local"]),
                "optimisation_loop": distribution([o["ms"] for o in opt if o["kind"] in ("loop", "final")]),
                "map_corrections": distribution([c["ms"] for c in corrections]),
            },
            "graph": {"keyframes": len(graph), "edges": graph.edge_counts(), "optimisations": len(opt),
                      "final": run.final_opt},
            "loop_closures": [lc.to_dict() for lc in closer.closures],
            "loop": closer.summary(),
            "map_corrections": {"count": len(corrections), "surfels_moved": sum(c["surfels"] for c in corrections)},
            "skipped_frames": [{"index": i, "reason": r} for i, r in reader.skipped],
            "dropped_frames": sorted(reader.dropped),
        }
