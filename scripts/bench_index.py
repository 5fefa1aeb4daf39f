#!/usr/bin/env python
"""Keyframe-index benchmark: single-query latency, recall@1 against exact search, build time and memory.

Examples::

    # the default grid at 10k and 100k keyframes (random and surrogate embeddings, both query kinds)
    OMP_NUM_THREADS=1 nice -n 5 python scripts/bench_index.py --sizes 10000 100000 --out outputs/bench_index.json
    # Markdown table of earlier runs
    python scripts/bench_index.py --table outputs/bench_index.json
    # one 1M run, one backend, two build threads
    OMP_NUM_THREADS=1 nice -n 5 python scripts/bench_index.py --sizes 1000000 --backends faiss-hnsw \\
        --datasets surrogate --build-threads 2 --out outputs/bench_index_1m.json

Data sets (``--dim`` 1000, the Siamese models' Linear(512, 1000) + Sigmoid head):

- ``random``: i.i.d. uniform [0, 1) components (no structure at all: the hard case for graphs).
- ``real``: rows of ``--embeddings``, a trained model's embeddings of rendered images (as many
  keyframes as there are images; see docs/keyframe_map.md for the set measured).
- ``surrogate`` (no trained Siamese model exists at 1M keyframes, so this stands in for real
  embeddings, and says so): flights of ``--flight-length`` keyframes whose rank-``--rank``
  latent state follows an AR(1) process z_t = a z_(t-1) + sqrt(1 - a^2) e_t (a = 0.99, so
  neighbouring keyframes look alike and the correlation length is ~100 keyframes), decoded
  as sigmoid(z W + b + n) with W ~ N(0, 4/rank), b ~ N(0, 0.25), n ~ N(0, 0.1^2) per component:
  values in (0, 1) like the model's head, low intrinsic dimension, near-duplicates along a flight.

Queries (``--queries`` of each kind, the same for every backend):

- ``revisit`` (the loop-closure workload): a stored keyframe plus Gaussian noise of per-component
  standard deviation ``--noise`` x (the data set's mean per-component standard deviation).
- ``random``: fresh vectors drawn like the data set (new uniform vectors / new flights).

Backends: ``hnsw`` (hnswlib), ``faiss-hnsw`` (FAISS IndexHNSWFlat on the full vectors) and
``faiss-pca-hnsw`` (FAISS HNSW over a ``--reduce-dim`` PCA projection fitted on the first
50000 rows, the best ``--candidates`` re-ranked exactly on the full vectors), as
``vloc_runtime.vector_index`` implements them.

Recall@1 is the share of queries whose returned nearest row is exact search's nearest row
(ties counted as hits when the distances agree to 1e-6). Latency is one query per call through
``VectorIndex.search`` (Python call overhead included): mean, p50, p95 over ``--latency-queries``
queries after ``--warmup`` untimed ones. Build time is the wall time of adding all rows
(``--build-threads`` threads), memory the process RSS growth over the build and the index's
own size estimate. Timings depend on the machine's load: the JSON records the CPU, thread
settings and load averages before and after each run.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
from vloc_runtime.formats import atomic_write_text
from vloc_runtime.vector_index import HNSW_EF_CONSTRUCTION, HNSW_M, ExactIndex, make_index

APPROXIMATE = ("hnsw", "faiss-hnsw", "faiss-pca-hnsw")


def rss_bytes() -> int:
    with open("/proc/self/status") as handle:
        for line in handle:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    return 0


def machine_info() -> dict:
    from vloc_train.run.provenance import cpu_model

    return {
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "platform": platform.platform(),
    }


def load_average() -> list[float]:
    return [round(value, 2) for value in os.getloadavg()]


def random_dataset(count: int, dim: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = np.empty((count, dim), dtype=np.float32)
    for start in range(0, count, 65536):
        stop = min(count, start + 65536)
        out[start:stop] = rng.random((stop - start, dim), dtype=np.float32)
    return out


class Surrogate:
    """Flights of AR(1) latent states decoded to sigmoid embeddings (see the module docstring)."""

    def __init__(self, dim: int, rank: int, flight_length: int, seed: int, memory: float = 0.99):
        rng = np.random.default_rng(seed)
        self.dim, self.rank, self.flight_length, self.memory = dim, rank, flight_length, memory
        self.decoder = rng.normal(0.0, 2.0 / np.sqrt(rank), (rank, dim)).astype(np.float32)
        self.bias = rng.normal(0.0, 0.5, dim).astype(np.float32)

    def sample(self, count: int, seed: int) -> np.ndarray:
        rng = np.random.default_rng(seed)
        out = np.empty((count, self.dim), dtype=np.float32)
        innovation = np.sqrt(1.0 - self.memory**2)
        for start in range(0, count, self.flight_length):
            length = min(self.flight_length, count - start)
            latent = np.empty((length, self.rank), dtype=np.float32)
            latent[0] = rng.normal(size=self.rank)
            steps = rng.normal(size=(length, self.rank)).astype(np.float32) * innovation
            for t in range(1, length):
                latent[t] = self.memory * latent[t - 1] + steps[t]
            pre = latent @ self.decoder + self.bias + rng.normal(0.0, 0.1, (length, self.dim)).astype(np.float32)
            out[start : start + length] = 1.0 / (1.0 + np.exp(-pre))
        return out


def make_queries(data: np.ndarray, kind: str, count: int, noise: float, fresh, seed: int) -> tuple[np.ndarray, dict]:
    rng = np.random.default_rng(seed)
    if kind == "revisit":
        sources = rng.choice(len(data), size=count, replace=False)
        sigma = float(noise * np.mean(np.std(data[rng.choice(len(data), size=min(len(data), 5000), replace=False)], axis=0)))
        queries = data[sources] + rng.normal(0.0, sigma, (count, data.shape[1])).astype(np.float32)
        offsets = np.linalg.norm(queries - data[sources], axis=1)
        return queries, {"noise_sigma_per_component": sigma, "mean_distance_to_source": float(offsets.mean())}
    return fresh(count, seed), {}


def ground_truth(exact: ExactIndex, queries: np.ndarray, batch: int = 64) -> tuple[np.ndarray, np.ndarray]:
    distances, indices = [], []
    for start in range(0, len(queries), batch):
        d, i = exact.search(queries[start : start + batch], 1)
        distances.append(d[:, 0])
        indices.append(i[:, 0])
    return np.concatenate(distances), np.concatenate(indices)


def latency_ms(index, queries: np.ndarray, warmup: int) -> dict:
    for query in queries[:warmup]:
        index.search(query, 1)
    times = []
    for query in queries[warmup:]:
        start = time.perf_counter()
        index.search(query, 1)
        times.append((time.perf_counter() - start) * 1e3)
    times = np.asarray(times)
    return {
        "mean_ms": float(times.mean()),
        "p50_ms": float(np.percentile(times, 50)),
        "p95_ms": float(np.percentile(times, 95)),
        "timed_queries": len(times),
    }


def recall_at_1(index, queries: np.ndarray, truth_distance: np.ndarray, truth_index: np.ndarray) -> float:
    hits = 0
    for query, best_distance, best_index in zip(queries, truth_distance, truth_index):
        distance, found = index.search(query, 1)
        if found[0, 0] == best_index or abs(distance[0, 0] - best_distance) <= 1e-6 * max(1.0, best_distance):
            hits += 1
    return hits / len(queries)


def log(message: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


def bench_size(args, dataset: str, count: int, results: list, out_path: Path | None, header: dict) -> None:
    log(f"{dataset} {count}: generating")
    if dataset == "random":
        data = random_dataset(count, args.dim, args.seed)

        def fresh(n, seed):
            return random_dataset(n, args.dim, seed + 7919)
    elif dataset == "real":
        embeddings = np.load(args.embeddings, mmap_mode="r")
        if embeddings.ndim != 2 or len(embeddings) < count + args.queries:
            raise SystemExit(f"--embeddings {args.embeddings}: shape {embeddings.shape}; {count} keyframes and "
                             f"{args.queries} held-out rows for the random queries are needed")
        data = np.ascontiguousarray(embeddings[:count], dtype=np.float32)

        def fresh(n, seed):  # images the map does not hold: the rows after the keyframes
            return np.ascontiguousarray(embeddings[count:count + n], dtype=np.float32)
    else:
        surrogate = Surrogate(args.dim, args.rank, args.flight_length, args.seed)
        data = surrogate.sample(count, args.seed)

        def fresh(n, seed):
            return surrogate.sample(n, seed + 7919)

    rss_before = rss_bytes()
    start = time.perf_counter()
    if args.distance == "euclidean":
        exact = ExactIndex.adopt(data)  # the generated array itself: no second 4 GB copy at 1M
    else:
        exact = ExactIndex(args.dim, args.distance, capacity=count)
        exact.add(data)
    exact_build = time.perf_counter() - start
    query_sets = {}
    for kind in args.query_kinds:
        queries, info = make_queries(data, kind, args.queries, args.noise, fresh, args.seed + 1)
        log(f"{dataset} {count}: exact ground truth for {len(queries)} {kind} queries")
        start = time.perf_counter()
        truth = ground_truth(exact, queries)
        info["ground_truth_s"] = time.perf_counter() - start
        info["median_true_nn_distance"] = float(np.median(truth[0]))
        query_sets[kind] = (queries, truth, info)
    exact_latency = latency_ms(exact, query_sets[args.query_kinds[0]][0][: args.exact_latency_queries + args.warmup], args.warmup)
    results.append(
        {
            "dataset": dataset,
            "keyframes": count,
            "backend": "exact",
            "parameters": {},
            "build_s": exact_build,
            "rss_delta_bytes": rss_bytes() - rss_before,
            "index_bytes": exact.memory_bytes(),
            "latency": exact_latency,
            "recall_at_1": {kind: 1.0 for kind in query_sets},
            "queries": {kind: info for kind, (_, _, info) in query_sets.items()},
        }
    )
    log(f"{dataset} {count}: exact {exact_latency['mean_ms']:.2f} ms/query")
    write(out_path, header, results)
    for backend in args.backends:
        for m in args.M:
            gc.collect()
            rss_before = rss_bytes()
            extra = {}
            if backend == "faiss-pca-hnsw":  # re-ranks on the exact index's rows (a keyframe map's store)
                extra = {"reduce_dim": args.reduce_dim, "candidates": args.candidates, "store": exact}
            index = make_index(
                backend, args.dim, args.distance, M=m, ef_construction=args.ef_construction, threads=args.build_threads, **extra
            )
            if hasattr(index, "reserve"):
                index.reserve(count)
            log(f"{dataset} {count}: building {backend} M={m} ef_construction={args.ef_construction}")
            start = time.perf_counter()
            for chunk in range(0, count, 50000):
                index.add(data[chunk : chunk + 50000])
            build = time.perf_counter() - start
            rss_delta = rss_bytes() - rss_before
            index.threads = 1  # single queries, one thread
            log(f"{dataset} {count}: {backend} M={m} built in {build:.1f} s")
            for ef in args.ef_search:
                index.set_ef_search(ef)
                recalls, latencies = {}, {}
                for kind, (queries, truth, _) in query_sets.items():
                    recalls[kind] = recall_at_1(index, queries, *truth)
                    latencies[kind] = latency_ms(index, queries[: args.latency_queries + args.warmup], args.warmup)
                results.append(
                    {
                        "dataset": dataset,
                        "keyframes": count,
                        "backend": backend,
                        "parameters": {
                            **{key: value for key, value in index.parameters().items() if key != "threads"},
                            "build_threads": args.build_threads,
                        },
                        "build_s": build,
                        "rss_delta_bytes": rss_delta,
                        "index_bytes": index.memory_bytes(),
                        "latency": latencies[args.query_kinds[0]],
                        "latency_by_query_kind": latencies,
                        "recall_at_1": recalls,
                        "load_average": load_average(),
                    }
                )
                log(
                    f"{dataset} {count}: {backend} M={m} ef={ef}: "
                    + ", ".join(f"{kind} recall {recalls[kind]:.3f} {latencies[kind]['mean_ms']:.3f} ms" for kind in recalls)
                )
                write(out_path, header, results)
            del index
    del exact, data


def write(out_path: Path | None, header: dict, results: list) -> None:
    if out_path is not None:
        header["load_average_now"] = load_average()
        atomic_write_text(out_path, json.dumps({**header, "results": results}, indent=2) + "\n")


def markdown_table(paths: list[Path]) -> str:
    """One Markdown row per (data set, size, backend, parameters) of benchmark JSON files."""
    lines = [
        "| data | keyframes | backend | M / ef_search / reduce_dim | build s | index MB | RSS +MB "
        "| revisit recall@1 | random recall@1 | mean ms | p50 ms | p95 ms | load avg |",
        "| --- | ---: | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |",
    ]
    for path in paths:
        report = json.loads(Path(path).read_text())
        for row in report["results"]:
            parameters = row["parameters"]
            settings = "-" if not parameters else f"{parameters['M']} / {parameters['ef_search']} / {parameters.get('reduce_dim', '-')}"
            recall = row["recall_at_1"]
            latency = row["latency"]
            load = row.get("load_average", report.get("load_average_start"))
            lines.append(
                f"| {row['dataset']} | {row['keyframes']} | {row['backend']} | {settings} | {row['build_s']:.1f} "
                f"| {row['index_bytes'] / 2**20:.0f} | {row['rss_delta_bytes'] / 2**20:.0f} "
                f"| {recall.get('revisit', float('nan')):.3f} | {recall.get('random', float('nan')):.3f} "
                f"| {latency['mean_ms']:.3f} | {latency['p50_ms']:.3f} | {latency['p95_ms']:.3f} | {load[0] if load else '-'} |"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    if argv is None:
        argv = sys.argv[1:]
    if argv[:1] == ["--table"]:  # bench_index.py --table A.json [B.json ...]: Markdown of earlier runs
        print(markdown_table([Path(path) for path in argv[1:]]))
        return 0
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[10000, 100000])
    parser.add_argument("--datasets", nargs="+", choices=("random", "surrogate", "real"), default=["random", "surrogate"])
    parser.add_argument("--embeddings", type=Path, default=None,
                        help="real: an N x D .npy of a trained model's embeddings (vloc-runtime embed); the first "
                             "SIZE rows are the map, the next --queries rows the fresh (random-kind) queries")
    parser.add_argument("--backends", nargs="+", choices=APPROXIMATE, default=list(APPROXIMATE))
    parser.add_argument("--query-kinds", nargs="+", choices=("revisit", "random"), default=["revisit", "random"])
    parser.add_argument("--dim", type=int, default=1000)
    parser.add_argument("--distance", default="euclidean", choices=("euclidean", "l2_euclidean", "cosine"))
    parser.add_argument("--M", type=int, nargs="+", default=[HNSW_M])
    parser.add_argument("--ef-construction", type=int, default=HNSW_EF_CONSTRUCTION)
    parser.add_argument("--ef-search", type=int, nargs="+", default=[16, 32, 64, 128])
    parser.add_argument("--build-threads", type=int, default=1)
    parser.add_argument("--reduce-dim", type=int, default=128, help="faiss-pca-hnsw: PCA dimensions of the graph")
    parser.add_argument("--candidates", type=int, default=32, help="faiss-pca-hnsw: rows re-ranked on full vectors")
    parser.add_argument("--queries", type=int, default=1000, help="queries of each kind for recall (default 1000)")
    parser.add_argument("--latency-queries", type=int, default=500)
    parser.add_argument("--exact-latency-queries", type=int, default=50)
    parser.add_argument("--warmup", type=int, default=20)
    parser.add_argument("--noise", type=float, default=0.25, help="revisit noise / mean per-component std (default 0.25)")
    parser.add_argument("--rank", type=int, default=32)
    parser.add_argument("--flight-length", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    if "real" in args.datasets:
        if args.embeddings is None or not args.embeddings.is_file():
            parser.error(f"--datasets real needs --embeddings FILE.npy (got {args.embeddings})")
        args.dim = int(np.load(args.embeddings, mmap_mode="r").shape[1])
    header = {
        "command": " ".join([os.path.basename(sys.argv[0]), *argv]),
        "machine": machine_info(),
        "load_average_start": load_average(),
        "settings": {key: (str(value) if isinstance(value, Path) else value) for key, value in vars(args).items()},
    }
    results: list = []
    for count in args.sizes:
        for dataset in args.datasets:
            bench_size(args, dataset, count, results, args.out, header)
    write(args.out, header, results)
    if args.out is None:
        print(json.dumps({**header, "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
