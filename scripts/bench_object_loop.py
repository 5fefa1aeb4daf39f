"""Matching cost of the object-loop detector per frame against 50 key historical frames (issue 12 goal: < 1 ms).

Times ``ObjectLoopDetector.best_match`` (signature test, same-class assignment, mean IoU; options
as in the table) for each query against a fixed set of key frames, in two cases:

- ``dataset``: key frames and queries are the place objects of the objects set's label files
  (the first ``--keyframes`` frames are the key frames, the next ``--queries`` the queries);
- ``worst``: every key frame has the query's signature (all of them go through the assignment),
  built from the dataset's frames by jittering one frame's boxes.

Writes JSON (``--out``): per case and option, the median and 95th percentile microseconds per query,
wall clock and CPU (process) time, the CPU median of ``best_match_exhaustive`` (the key-frame-by-key-frame
reference) in the same run, and the load average (the machine is shared).

    python scripts/bench_object_loop.py --dataset datasets/objects_small --out outputs/bench/object_loop.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import cv2
import numpy as np
import yaml
from vloc_runtime import object_loop_pipeline as P
from vloc_runtime.formats import atomic_write_text
from vloc_runtime.object_loop import FrameObjects, ObjectLoopDetector
from vloc_runtime.semantic_library import read_library

OPTIONS = {"paper": (0, False), "tolerance 1": (1, False), "align": (0, True), "tolerance 1 + align": (1, True)}


def _time_queries(match, queries: list[FrameObjects], repeats: int) -> tuple[list[float], list[float]]:
    """Wall and CPU (process) microseconds per query; on a shared machine the CPU time is the steadier figure."""
    wall, cpu = [], []
    for _ in range(repeats):
        for query in queries:
            start, start_cpu = time.perf_counter(), time.process_time()
            match(query)
            wall.append((time.perf_counter() - start) * 1e6)
            cpu.append((time.process_time() - start_cpu) * 1e6)
    return wall, cpu


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", type=Path, default=Path("datasets/objects_small"))
    parser.add_argument("--library", type=Path, default=Path("configs/library/synth_objects.yaml"))
    parser.add_argument("--keyframes", type=int, default=50)
    parser.add_argument("--queries", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", type=Path, default=Path("outputs/bench/object_loop.json"))
    args = parser.parse_args(argv)
    library = read_library(args.library)
    names = list(yaml.safe_load((args.dataset / "dataset.yaml").read_text())["names"])
    labels = sorted((args.dataset / "labels").rglob("*.txt"))
    width, height = cv2.imread(str(next((args.dataset / "images").rglob("*.png")))).shape[1::-1]
    places = [o for o in P.library_objects([P.read_label_objects(p, names, width, height) for p in labels], library) if len(o)]
    if len(places) < args.keyframes + args.queries:
        raise SystemExit(f"{args.dataset}: {len(places)} frames with place objects, need {args.keyframes + args.queries}")
    keyframes, queries = places[: args.keyframes], places[args.keyframes: args.keyframes + args.queries]
    rng = np.random.default_rng(0)
    busiest = max(places, key=len)
    worst_keys = [FrameObjects(busiest.boxes + rng.normal(0, 4, busiest.boxes.shape), busiest.class_names, busiest.scores)
                  for _ in range(args.keyframes)]
    worst_queries = [FrameObjects(busiest.boxes + rng.normal(0, 4, busiest.boxes.shape), busiest.class_names, busiest.scores)
                     for _ in range(args.queries)]
    results = {}
    for case, (keys, qs) in {"dataset": (keyframes, queries), "worst": (worst_keys, worst_queries)}.items():
        for option, (tolerance, align) in OPTIONS.items():
            detector = ObjectLoopDetector(library, 0.8, tolerance, align, [(i, k) for i, k in enumerate(keys)])
            _time_queries(detector.best_match, qs[:5], 1)  # warm-up (imports, caches)
            wall, cpu = (sorted(samples) for samples in _time_queries(detector.best_match, qs, args.repeats))
            # The key-frame-by-key-frame reference, in the same conditions (one repeat: it is the slow one).
            reference = sorted(_time_queries(detector.best_match_exhaustive, qs, 1)[1])
            results[f"{case}/{option}"] = {
                "median_us": round(statistics.median(wall), 1),
                "p95_us": round(wall[int(0.95 * (len(wall) - 1))], 1),
                "cpu_median_us": round(statistics.median(cpu), 1),
                "cpu_p95_us": round(cpu[int(0.95 * (len(cpu) - 1))], 1),
                "exhaustive_cpu_median_us": round(statistics.median(reference), 1),
                "keyframes": len(keys), "queries": len(qs), "objects_per_worst_frame": len(busiest),
            }
            row = results[f"{case}/{option}"]
            print(f"{case:8s} {option:20s} wall median {row['median_us']:8.1f} us  p95 {row['p95_us']:8.1f} us  "
                  f"cpu median {row['cpu_median_us']:8.1f} us  p95 {row['cpu_p95_us']:8.1f} us  "
                  f"exhaustive cpu median {row['exhaustive_cpu_median_us']:8.1f} us")
    record = {"benchmark": "object loop matching per query frame", "goal_us": 1000, "keyframes": args.keyframes,
              "load_average": [round(x, 2) for x in os.getloadavg()],
              "python": platform.python_version(), "cpu": platform.processor() or platform.machine(),
              "results": results}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out, json.dumps(record, indent=2) + "\n")
    print(f"-> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
