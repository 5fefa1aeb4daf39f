"""Detection metrics against pycocotools (the reference), plus the CLI and plots."""

from __future__ import annotations

import contextlib
import io
import json

import numpy as np
import pytest

from vloc_train.cli.metrics import main as metrics_main
from vloc_train.metrics.detection import ImageBoxes, evaluate_detections, save_detection_plots

pycocotools = pytest.importorskip("pycocotools")
from pycocotools.coco import COCO  # noqa: E402
from pycocotools.cocoeval import COCOeval  # noqa: E402


def random_set(seed: int, num_images: int = 12, num_classes: int = 4):
    """Ground truth and noisy predictions (jittered copies, misses, false positives, wrong classes)."""
    rng = np.random.default_rng(seed)
    gt_json = {"images": [], "annotations": [], "categories": [{"id": c + 1, "name": f"c{c}"} for c in range(num_classes)]}
    results = []
    for image_id in range(1, num_images + 1):
        gt_json["images"].append({"id": image_id, "width": 320, "height": 320, "file_name": f"{image_id}.png"})
        for _ in range(rng.integers(0, 6)):
            x, y = rng.uniform(0, 250, 2)
            w, h = rng.uniform(8, 70, 2)
            cls = int(rng.integers(num_classes))
            gt_json["annotations"].append({"id": len(gt_json["annotations"]) + 1, "image_id": image_id, "category_id": cls + 1,
                                           "bbox": [x, y, w, h], "area": w * h, "iscrowd": 0})
            for _ in range(rng.integers(0, 3)):  # 0-2 detections per object, jittered
                jitter = rng.normal(0, 0.12, 4) * [w, h, w, h]
                pred_cls = cls if rng.random() > 0.1 else int(rng.integers(num_classes))
                results.append({"image_id": image_id, "category_id": pred_cls + 1,
                                "bbox": [x + jitter[0], y + jitter[1], max(w + jitter[2], 1), max(h + jitter[3], 1)], "score": float(rng.random())})
        for _ in range(rng.integers(0, 4)):  # false positives
            x, y = rng.uniform(0, 250, 2)
            results.append({"image_id": image_id, "category_id": int(rng.integers(num_classes)) + 1,
                            "bbox": [x, y, *rng.uniform(8, 60, 2)], "score": float(rng.random() * 0.8)})
    return gt_json, results


def pycocotools_map(gt_json: dict, results: list) -> tuple[float, float]:
    with contextlib.redirect_stdout(io.StringIO()):
        coco_gt = COCO()
        coco_gt.dataset = json.loads(json.dumps(gt_json))
        coco_gt.createIndex()
        coco_dt = coco_gt.loadRes(json.loads(json.dumps(results)))
        evaluator = COCOeval(coco_gt, coco_dt, "bbox")
        evaluator.evaluate()
        evaluator.accumulate()
        evaluator.summarize()
    return float(evaluator.stats[1]), float(evaluator.stats[0])


def to_image_boxes(gt_json: dict, results: list):
    ids = sorted(image["id"] for image in gt_json["images"])
    def xyxy(b):
        return [b[0], b[1], b[0] + b[2], b[1] + b[3]]
    gt = [ImageBoxes(np.array([xyxy(a["bbox"]) for a in gt_json["annotations"] if a["image_id"] == i]).reshape(-1, 4),
                     [a["category_id"] - 1 for a in gt_json["annotations"] if a["image_id"] == i]) for i in ids]
    pred = [ImageBoxes(np.array([xyxy(r["bbox"]) for r in results if r["image_id"] == i]).reshape(-1, 4),
                       [r["category_id"] - 1 for r in results if r["image_id"] == i],
                       [r["score"] for r in results if r["image_id"] == i]) for i in ids]
    return gt, pred


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_map_matches_pycocotools(seed):
    gt_json, results = random_set(seed)
    reference_map50, reference_map = pycocotools_map(gt_json, results)
    gt, pred = to_image_boxes(gt_json, results)
    ours = evaluate_detections(gt, pred, [c["name"] for c in gt_json["categories"]])
    assert ours.map50 == pytest.approx(reference_map50, abs=1e-3)
    assert ours.map50_95 == pytest.approx(reference_map, abs=1e-3)
    assert 0.05 < ours.map50 < 0.99  # the sets are neither trivial nor hopeless


def test_cli_matches_pycocotools(tmp_path, capsys):
    gt_json, results = random_set(7)
    (tmp_path / "gt.json").write_text(json.dumps(gt_json))
    (tmp_path / "pred.json").write_text(json.dumps(results))
    assert metrics_main(["detection", "--gt", str(tmp_path / "gt.json"), "--pred", str(tmp_path / "pred.json")]) == 0
    report = json.loads(capsys.readouterr().out)
    reference_map50, reference_map = pycocotools_map(gt_json, results)
    assert report["map50"] == pytest.approx(reference_map50, abs=1e-3)
    assert report["map50_95"] == pytest.approx(reference_map, abs=1e-3)
    assert set(report["per_class"]) <= {"c0", "c1", "c2", "c3"}


def test_cli_rejects_unknown_category(tmp_path, capsys):
    gt_json, results = random_set(8)
    results.append({"image_id": 1, "category_id": 99, "bbox": [0, 0, 5, 5], "score": 0.5})
    (tmp_path / "gt.json").write_text(json.dumps(gt_json))
    (tmp_path / "pred.json").write_text(json.dumps(results))
    assert metrics_main(["detection", "--gt", str(tmp_path / "gt.json"), "--pred", str(tmp_path / "pred.json")]) == 2
    assert "category_id 99" in capsys.readouterr().err


def test_perfect_predictions_score_one_and_precision_recall_are_sane(tmp_path):
    gt = [ImageBoxes([[10, 10, 50, 50], [60, 60, 90, 100]], [0, 1]), ImageBoxes([[5, 5, 25, 25]], [1])]
    pred = [ImageBoxes(g.boxes_xyxy, g.class_ids, np.full(len(g.class_ids), 0.9)) for g in gt]
    pred[1] = ImageBoxes([[5, 5, 25, 25], [100, 100, 120, 120]], [1, 0], [0.9, 0.3])  # one false positive, low score
    result = evaluate_detections(gt, pred, ["a", "b"])
    assert result.map50 == pytest.approx(1.0) and result.map50_95 == pytest.approx(1.0)
    assert result.precision == pytest.approx(1.0, abs=1e-3) and result.recall == pytest.approx(1.0, abs=1e-3)
    assert result.confusion[0, 0] == 1 and result.confusion[1, 1] == 2 and result.confusion[0, 2] == 1
    paths = save_detection_plots(result, tmp_path)
    assert [p.name for p in paths] == ["pr_curve.png", "f1_curve.png", "confusion_matrix.png"]
    assert all(p.stat().st_size > 1000 for p in paths)
