"""Score a Siamese checkpoint and the classical baselines on one pairs CSV or query/reference folders.

Every method (the network, then each baseline of :mod:`vloc_train.eval.baselines`) gives a
distance per pair and a query x reference distance matrix; the same functions score them
all, so the table puts every figure beside its floor:

- pairs: ``pairs/<key>`` at the checkpoint's own threshold (the one validation chose; no
  threshold is chosen here), and ``pairs_best/<key>`` at the best-accuracy threshold on
  these very pairs (optimistic; the only threshold a baseline has);
- retrieval: ``retrieval/recall_at_{1,5,10}``, ``retrieval/auc_pr`` and
  ``retrieval/recall_at_100p`` of the best-match decision (:mod:`vloc_train.metrics.retrieval`).

Baselines sit under ``baselines.<name>`` with the same keys. Plots: PR curves of the pairs
and of the best-match decision for every method, the network's distance histograms (true
against false), and a contact sheet of its worst mistakes.
"""

from __future__ import annotations

import csv
import io
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from vloc_runtime.formats import FormatError, atomic_write_bytes, atomic_write_text

from vloc_train.eval.baselines import build_baselines, distance_matrix, pair_distances
from vloc_train.eval.inputs import PairSet, RetrievalSet
from vloc_train.metrics.pairs import METRIC_KEYS, evaluate_pairs, pr_curve
from vloc_train.metrics.retrieval import RETRIEVAL_KEYS, best_match_pr_curve, best_matches, retrieval_metrics

log = logging.getLogger(__name__)

MODEL = "model"


@dataclass(frozen=True)
class FileEvalSettings:
    batch_size: int = 64
    baselines: Sequence[str] = ("raw_pixels", "hog", "orb_ransac")
    raw_size: Sequence[int] = (24, 32)
    hog_size: Sequence[int] = (48, 64)
    orb_features: int = 500
    orb_max_matchings: int = 20000
    ks: Sequence[int] = (1, 5, 10)
    worst: int = 12


@dataclass
class MethodScores:
    """What one method produced: pair distances and/or a retrieval distance matrix, and their metrics."""

    name: str
    pair_distances: np.ndarray | None = None
    matrix: np.ndarray | None = None
    metrics: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


def read_images(paths: Sequence[Path]) -> dict[Path, np.ndarray]:
    images = {}
    for path in paths:
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise FormatError(path, "cannot decode image (corrupt or not an image)")
        images[path] = image
    return images


class NetworkMethod:
    """The checkpoint's branch as a method: embeddings through the runtime's own preprocessing."""

    name = MODEL
    pairwise_only = False

    def __init__(self, module: Any, batch_size: int):
        self.module = module.eval()
        self.batch_size = batch_size
        self.distance = str(module.hparams.distance)

    def describe_many(self, images: dict[Path, np.ndarray]) -> dict[Path, np.ndarray]:
        import torch
        from vloc_runtime.embedding import prepare_image

        paths = list(images)
        described: dict[Path, np.ndarray] = {}
        with torch.no_grad():
            for start in range(0, len(paths), self.batch_size):
                batch = paths[start : start + self.batch_size]
                tensor = torch.from_numpy(np.stack([prepare_image(images[p], self.module.input_size) for p in batch]))
                embeddings = self.module.network.embed(tensor.to(self.module.device)).float().cpu().numpy()
                described.update(zip(batch, embeddings))
        return described

    def distances(self, query: np.ndarray, keys: np.ndarray) -> np.ndarray:
        """The training side's own pair distance (float32, with its epsilon), so the checkpoint's
        threshold means here what it meant in the test stage."""
        import torch

        from vloc_train.models.siamese import pair_distance

        keys = torch.from_numpy(np.ascontiguousarray(keys, dtype=np.float32)).reshape(-1, np.asarray(query).size)
        query = torch.from_numpy(np.ascontiguousarray(query, dtype=np.float32)).reshape(1, -1).expand(keys.shape[0], -1)
        with torch.no_grad():
            return pair_distance(query, keys, self.distance).double().numpy()


def _describe(method: Any, images: dict[Path, np.ndarray]) -> dict[Path, Any]:
    if isinstance(method, NetworkMethod):
        return method.describe_many(images)
    return {path: method.describe(image) for path, image in images.items()}


def load_images(pair_set: PairSet | None, retrieval: RetrievalSet | None) -> dict[Path, np.ndarray]:
    """Every image the pairs and the query/reference folders name, decoded once."""
    paths: list[Path] = []
    if pair_set is not None:
        paths += [p for pair in pair_set.pairs for p in pair]
    if retrieval is not None:
        paths += retrieval.queries + retrieval.references
    return read_images(list(dict.fromkeys(paths)))


def score_method(method: Any, images: dict[Path, np.ndarray], pair_set: PairSet | None, retrieval: RetrievalSet | None,
                 settings: FileEvalSettings, threshold: float | None = None) -> MethodScores:  # fmt: skip
    """One method's pair distances, retrieval matrix and their metrics (``pairs/*`` at ``threshold`` when given)."""
    log.info("scoring %s on %d images", method.name, len(images))
    descriptions = _describe(method, images)
    result = MethodScores(method.name)
    if pair_set is not None:
        result.pair_distances = pair_distances(method, descriptions, pair_set.pairs)
        result.metrics.update(_pair_metrics(pair_set.labels, result.pair_distances, threshold))
    if retrieval is not None:
        matchings = len(retrieval.queries) * len(retrieval.references)
        if method.pairwise_only and matchings > settings.orb_max_matchings:
            result.notes.append(f"retrieval skipped: {matchings} image matchings > files.orb_max_matchings {settings.orb_max_matchings}")
        else:
            result.matrix = distance_matrix(method, [descriptions[q] for q in retrieval.queries], [descriptions[r] for r in retrieval.references])
            result.metrics.update({f"retrieval/{k}": v for k, v in retrieval_metrics(result.matrix, retrieval.positives, settings.ks).items()})
    return result


def score_baselines(images: dict[Path, np.ndarray], pair_set: PairSet | None, retrieval: RetrievalSet | None,
                    settings: FileEvalSettings) -> list[MethodScores]:  # fmt: skip
    """The classical floors of ``settings.baselines`` on the same images."""
    baselines = build_baselines(settings.baselines, settings.raw_size, settings.hog_size, settings.orb_features)
    return [score_method(baseline, images, pair_set, retrieval, settings) for baseline in baselines]


def score_network(module: Any, images: dict[Path, np.ndarray], pair_set: PairSet | None, retrieval: RetrievalSet | None,
                  settings: FileEvalSettings) -> MethodScores:  # fmt: skip
    """The checkpoint's network, its pair decisions at the threshold validation chose."""
    return score_method(NetworkMethod(module, settings.batch_size), images, pair_set, retrieval, settings, float(module.distance_threshold))


def evaluate_files(module: Any, pair_set: PairSet | None, retrieval: RetrievalSet | None, settings: FileEvalSettings,
                   out: Path) -> dict[str, Any]:  # fmt: skip
    """Score the network and the baselines; write plots/ and scores CSVs under ``out``; return the metrics."""
    if pair_set is None and retrieval is None:
        raise ValueError("nothing to evaluate: give a pairs CSV or query/reference folders")
    if retrieval is None and pair_set is not None:
        retrieval = pair_set.retrieval
    images = load_images(pair_set, retrieval)
    threshold = float(module.distance_threshold)
    scores = [score_network(module, images, pair_set, retrieval, settings), *score_baselines(images, pair_set, retrieval, settings)]
    network = scores[0]
    metrics: dict[str, Any] = dict(network.metrics)
    metrics["baselines"] = {s.name: {**s.metrics, **({"notes": s.notes} if s.notes else {})} for s in scores[1:]}
    metrics["table"] = results_table(scores, settings.ks)
    if pair_set is not None:
        metrics["pairs/source"] = str(pair_set.source)
        metrics["pairs/count"] = int(pair_set.labels.size)
        metrics["pairs/threshold_source"] = "checkpoint (chosen on validation)" if math.isfinite(threshold) else "none in the checkpoint"
    if retrieval is not None:
        metrics["retrieval/source"] = retrieval.source
    write_outputs(out, scores, pair_set, retrieval, images, threshold, settings)
    return metrics


def _pair_metrics(labels: np.ndarray, distances: np.ndarray, threshold: float | None) -> dict[str, float]:
    metrics: dict[str, float] = {}
    if 0 < labels.sum() < labels.size:
        best = evaluate_pairs(labels, distances).metrics
        metrics.update({f"pairs_best/{key}": best[key] for key in METRIC_KEYS})
    if threshold is not None and math.isfinite(threshold):
        own = evaluate_pairs(labels, distances, threshold)
        (tn, fp), (fn, tp) = own.confusion.tolist()
        metrics.update({f"pairs/{key}": own.metrics[key] for key in METRIC_KEYS})
        metrics.update({"pairs/tp": float(tp), "pairs/fp": float(fp), "pairs/tn": float(tn), "pairs/fn": float(fn)})
    return metrics


def _cell(metrics: dict[str, Any], key: str) -> str:
    value = metrics.get(key)
    return f"{value:.3f}" if isinstance(value, float) and math.isfinite(value) else "n/a"


def results_table(scores: Sequence[MethodScores], ks: Sequence[int]) -> str:
    """Markdown: one row per method, pair columns then retrieval columns (absent ones n/a)."""
    columns = [("pairs_best/auc_roc", "ROC AUC"), ("pairs_best/auc_pr", "PR AUC"), ("pairs_best/recall_at_100p", "R@100%P"),
               ("pairs_best/accuracy", "best acc."), ("pairs/accuracy", "acc. @ own thr.")]  # fmt: skip
    columns += [(f"retrieval/recall_at_{k}", f"R@{k}") for k in ks]
    columns += [("retrieval/auc_pr", "best-match PR AUC"), ("retrieval/recall_at_100p", "best-match R@100%P")]
    present = [(key, title) for key, title in columns if any(key in s.metrics for s in scores)]
    lines = ["| method | " + " | ".join(title for _, title in present) + " |", "|---" * (len(present) + 1) + "|"]
    for s in scores:
        lines.append(f"| {s.name} | " + " | ".join(_cell(s.metrics, key) for key, _ in present) + " |")
    notes = [f"{s.name}: {note}" for s in scores for note in s.notes]
    return "\n".join(lines + ([""] + notes if notes else [])) + "\n"


# ---------------------------------------------------------------------------- outputs


def write_outputs(out: Path, scores: Sequence[MethodScores], pair_set: PairSet | None, retrieval: RetrievalSet | None,
                  images: dict[Path, np.ndarray], threshold: float, settings: FileEvalSettings) -> list[Path]:  # fmt: skip
    plots = Path(out) / "plots"
    plots.mkdir(parents=True, exist_ok=True)
    network = scores[0]
    written = []
    if pair_set is not None:
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(["image_a", "image_b", "label", "distance"])
        for (a, b), label, distance in zip(pair_set.pairs, pair_set.labels, network.pair_distances):
            writer.writerow([str(a), str(b), int(label), f"{distance:.6g}"])
        atomic_write_text(plots / "pairs_scores.csv", buffer.getvalue())
        written.append(plots / "pairs_scores.csv")
    if retrieval is not None and network.matrix is not None:
        matches = best_matches(network.matrix, retrieval.positives)
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(["query", "best_reference", "distance", "correct", "true_references"])
        for q, query in enumerate(retrieval.queries):
            truth = ";".join(str(retrieval.references[r]) for r in retrieval.positives[q])
            writer.writerow([str(query), str(retrieval.references[matches.reference[q]]), f"{matches.distance[q]:.6g}", int(matches.correct[q]), truth])
        atomic_write_text(plots / "retrieval_best_matches.csv", buffer.getvalue())
        written.append(plots / "retrieval_best_matches.csv")
    written += _figures(plots, scores, pair_set, retrieval, threshold)
    sheet = worst_mistakes_sheet(network, pair_set, retrieval, images, threshold, settings.worst)
    if sheet is not None:
        ok, encoded = cv2.imencode(".png", sheet)
        if ok:
            atomic_write_bytes(plots / "worst_mistakes.png", encoded.tobytes())
            written.append(plots / "worst_mistakes.png")
    return written


def _save(figure: Any, path: Path) -> Path:
    from matplotlib import pyplot as plt

    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=120, bbox_inches="tight")
    plt.close(figure)
    atomic_write_bytes(path, buffer.getvalue())
    return path


def _figures(plots: Path, scores: Sequence[MethodScores], pair_set: PairSet | None, retrieval: RetrievalSet | None,
             threshold: float) -> list[Path]:  # fmt: skip
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    written = []
    if pair_set is not None and pair_set.labels.sum() > 0:
        figure, axes = plt.subplots(figsize=(5, 4.5))
        for s in scores:
            precision, recall, _ = pr_curve(pair_set.labels, s.pair_distances)
            axes.step(np.r_[0.0, recall], np.r_[1.0, precision], where="pre", label=f"{s.name} (AP {s.metrics.get('pairs_best/auc_pr', float('nan')):.3f})")
        axes.set(xlabel="recall", ylabel="precision", title="pairs: precision-recall", xlim=(0, 1), ylim=(0, 1.02))
        axes.legend(loc="lower left", fontsize=8)
        written.append(_save(figure, plots / "pairs_pr.png"))
        figure, axes = plt.subplots(figsize=(5, 3.6))
        distances = scores[0].pair_distances
        bins = np.linspace(distances.min(), distances.max() + 1e-12, 40)
        axes.hist(distances[pair_set.labels == 1], bins=bins, alpha=0.6, label="same place (label 1)", color="tab:green")
        axes.hist(distances[pair_set.labels == 0], bins=bins, alpha=0.6, label="different places (label 0)", color="tab:red")
        if math.isfinite(threshold):
            axes.axvline(threshold, color="black", linestyle="--", linewidth=1, label=f"threshold {threshold:.3g}")
        axes.set(xlabel="distance", ylabel="pairs", title="network distances")
        axes.legend(fontsize=8)
        written.append(_save(figure, plots / "pairs_distance_histogram.png"))
    if retrieval is not None:
        figure, axes = plt.subplots(figsize=(5, 4.5))
        drawn = False
        for s in scores:
            if s.matrix is None:
                continue
            precision, recall, _ = best_match_pr_curve(best_matches(s.matrix, retrieval.positives))
            axes.step(np.r_[0.0, recall], np.r_[1.0, precision], where="pre", label=f"{s.name} (R@1 {s.metrics['retrieval/recall_at_1']:.3f})")
            drawn = True
        axes.set(xlabel="recall (answerable queries)", ylabel="precision", title="best-match decision: precision-recall", xlim=(0, 1), ylim=(0, 1.02))
        if drawn:
            axes.legend(loc="lower left", fontsize=8)
        written.append(_save(figure, plots / "retrieval_pr.png"))
        if scores[0].matrix is not None:
            matches = best_matches(scores[0].matrix, retrieval.positives)
            figure, axes = plt.subplots(figsize=(5, 3.6))
            bins = np.linspace(matches.distance.min(), matches.distance.max() + 1e-12, 30)
            axes.hist(matches.distance[matches.correct], bins=bins, alpha=0.6, label="best match right", color="tab:green")
            axes.hist(matches.distance[~matches.correct], bins=bins, alpha=0.6, label="best match wrong", color="tab:red")
            axes.set(xlabel="best-match distance", ylabel="queries", title="network best-match distances")
            axes.legend(fontsize=8)
            written.append(_save(figure, plots / "retrieval_distance_histogram.png"))
    return written


def _tile(image: np.ndarray, height: int = 96) -> np.ndarray:
    scale = height / image.shape[0]
    return cv2.resize(image, (max(1, round(image.shape[1] * scale)), height), interpolation=cv2.INTER_AREA)


def _row(images: Sequence[np.ndarray], caption: str, width: int) -> np.ndarray:
    tiles = np.concatenate([_tile(image) for image in images], axis=1)
    row = np.full((tiles.shape[0] + 22, width, 3), 255, np.uint8)
    row[22 : 22 + tiles.shape[0], : min(width, tiles.shape[1])] = tiles[:, :width]
    cv2.putText(row, caption, (4, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return row


def worst_mistakes_sheet(network: MethodScores, pair_set: PairSet | None, retrieval: RetrievalSet | None,
                         images: dict[Path, np.ndarray], threshold: float, count: int) -> np.ndarray | None:  # fmt: skip
    """The network's most confident mistakes, one row each: pairs (a | b), retrieval (query | wrong match | a true one)."""
    rows: list[tuple[list[np.ndarray], str]] = []
    if pair_set is not None and network.pair_distances is not None:
        distances, labels = network.pair_distances, pair_set.labels
        cut = threshold if math.isfinite(threshold) else float(network.metrics.get("pairs_best/threshold", np.median(distances)))
        # How far on the wrong side of the threshold each mistake is.
        margin = np.where(labels == 1, distances - cut, cut - distances)
        wrong = np.nonzero(margin > 0)[0]
        for index in wrong[np.argsort(-margin[wrong], kind="stable")][: max(count, 0)]:
            a, b = pair_set.pairs[index]
            kind = "same place called different" if labels[index] == 1 else "different places called same"
            rows.append(([images[a], images[b]], f"pair {index}: {kind}, d {distances[index]:.3g} (thr {cut:.3g}) {a.name} | {b.name}"))
    if retrieval is not None and network.matrix is not None:
        matches = best_matches(network.matrix, retrieval.positives)
        wrong = np.nonzero(~matches.correct)[0]
        for q in wrong[np.argsort(matches.distance[wrong], kind="stable")][: max(count, 0)]:
            shown = [images[retrieval.queries[q]], images[retrieval.references[matches.reference[q]]]]
            if retrieval.positives[q]:
                shown.append(images[retrieval.references[retrieval.positives[q][0]]])
            rows.append((shown, f"query {retrieval.queries[q].name}: best {retrieval.references[matches.reference[q]].name} "
                                f"d {matches.distance[q]:.3g} wrong" + (" | a true match" if retrieval.positives[q] else "")))  # fmt: skip
    if not rows:
        return None
    width = max(sum(_tile(image).shape[1] for image in shown) for shown, _ in rows)
    width = max(width, 560)
    return np.concatenate([_row(shown, caption, width) for shown, caption in rows], axis=0)


RESULT_KEYS = tuple(f"pairs/{k}" for k in METRIC_KEYS) + tuple(f"retrieval/{k}" for k in RETRIEVAL_KEYS)
