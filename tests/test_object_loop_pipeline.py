"""Object-loop pipeline (issue 12): PR metrics against hand computations, truth and label readers,
the library through the ONNX export, and ``vloc-runtime loop --method objects`` end to end."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from vloc_runtime import object_loop_pipeline as P
from vloc_runtime.cli import main as runtime_main
from vloc_runtime.errors import InputError
from vloc_runtime.model import load_onnx
from vloc_runtime.object_loop import FrameObjects
from vloc_runtime.semantic_library import SemanticLibrary, library_mapping, read_library

REPO = Path(__file__).resolve().parents[1]
SYNTH_LIBRARY = REPO / "configs" / "library" / "synth_objects.yaml"


def test_pr_metrics_match_a_hand_computation():
    # Five queries, four positives. Descending scores 0.9 (right), 0.8 (right), 0.7 (wrong), 0.6 (right), -inf (none).
    scores = np.array([0.8, 0.9, -np.inf, 0.6, 0.7])
    right = np.array([True, True, False, True, False])
    thresholds, precision, recall = P.pr_curve(scores, right, positives=4)
    assert thresholds.tolist() == [0.9, 0.8, 0.7, 0.6]
    assert precision.tolist() == pytest.approx([1.0, 1.0, 2 / 3, 3 / 4])
    assert recall.tolist() == pytest.approx([0.25, 0.5, 0.5, 0.75])
    metrics = P.loop_metrics(scores, right, positives=4, threshold=0.65)
    # Declared above 0.65: 0.9, 0.8, 0.7 -> 2 right of 3; recall 2/4.
    assert (metrics.declared, metrics.correct) == (3, 2)
    assert metrics.precision == pytest.approx(2 / 3) and metrics.recall == pytest.approx(0.5)
    assert metrics.max_recall_at_full_precision == pytest.approx(0.5)
    # AP = 0.25 * 1 + 0.25 * 1 + 0 * 2/3 + 0.25 * 3/4
    assert metrics.pr_auc == pytest.approx(0.25 + 0.25 + 0.1875)


def test_pr_metrics_tied_scores_form_one_point_and_a_wrong_first_match_gives_zero():
    scores, right = np.array([0.9, 0.9, 0.5]), np.array([True, False, True])
    _, precision, recall = P.pr_curve(scores, right, positives=2)
    assert precision.tolist() == pytest.approx([0.5, 2 / 3]) and recall.tolist() == pytest.approx([0.5, 1.0])
    assert P.loop_metrics(scores, right, 2, 0.95).max_recall_at_full_precision == 0.0
    nothing = P.loop_metrics(scores, right, 2, 0.95)
    assert nothing.declared == 0 and nothing.precision == 1.0 and nothing.recall == 0.0


def test_best_matches_skip_incomparable_candidates():
    objects = [FrameObjects([[0, 0, 10, 10]], ("car",), [1.0]), FrameObjects([[0, 0, 10, 10]], ("bench",), [1.0]),
               FrameObjects([[0, 0, 10, 8]], ("car",), [1.0]), FrameObjects([[50, 50, 60, 60]], ("tree",), [1.0])]
    best = P.best_matches([2, 3], lambda q: np.arange(q), P.object_scores(objects))
    assert (best[0].match, best[0].score) == (0, pytest.approx(0.8))
    assert best[1].match == -1 and best[1].score == -np.inf


def test_loop_truth_and_label_readers(tmp_path):
    truth_file = tmp_path / "truth.csv"
    truth_file.write_text("image,reference,footprint_iou,loop\nb.png,a.png,0.61,1\nc.png,a.png,0.2,0\n")
    truth = P.read_loop_truth(truth_file)
    assert truth.is_loop("a.png", "b.png") and truth.is_loop("b.png", "a.png") and not truth.is_loop("c.png", "a.png")
    label = tmp_path / "a.txt"
    label.write_text("1 0.5 0.5 0.25 0.5\n")
    objects = P.read_label_objects(label, ["car", "bench"], 640, 480)
    assert objects.class_names == ("bench",)
    assert objects.boxes.tolist() == [[240.0, 120.0, 400.0, 360.0]]
    label.write_text("7 0.5 0.5 0.25 0.5\n")
    with pytest.raises(Exception, match="class 7"):
        P.read_label_objects(label, ["car", "bench"], 640, 480)


def test_library_config_matches_the_generated_objects_dataset():
    from vloc_train.data.synth.object_scene import DYNAMIC_NAMES, STATIC_NAMES

    library = read_library(SYNTH_LIBRARY)
    assert list(library.static) == STATIC_NAMES and list(library.dynamic) == DYNAMIC_NAMES
    assert len(library.static) >= 12 and len(library.dynamic) >= 3


def test_semantic_library_round_trips_through_the_onnx_export(tmp_path):
    from vloc_train.export.onnx_export import export_onnx
    from vloc_train.lit.detect import DetectionModule

    library = read_library(SYNTH_LIBRARY)
    names = ["car", "person", "bench"]
    module = DetectionModule(num_classes=3, class_names=names, imgsz=64, semantic_library=library).eval()
    assert module.hparams.semantic_library == library.to_mapping()
    path = export_onnx(module, tmp_path / "tiny.onnx").path
    model = load_onnx(path, "detect")
    assert P.library_of_model(model) == library
    assert SemanticLibrary.from_json(model.raw_metadata["semantic_library"]) == library
    # A detector exported without a library: its metadata lacks the key (no second export needed to see that).
    assert "semantic_library" not in DetectionModule(num_classes=3, class_names=names, imgsz=64).export_metadata()

    class Plain:
        raw_metadata = {key: value for key, value in model.raw_metadata.items() if key != "semantic_library"}
        path = "plain.onnx"

    with pytest.raises(InputError, match="semantic_library"):
        P.library_of_model(Plain())


def test_library_mapping_accepts_config_mappings_and_refuses_others():
    values = yaml.safe_load(SYNTH_LIBRARY.read_text())
    assert library_mapping(values) == read_library(SYNTH_LIBRARY).to_mapping()
    assert library_mapping(None) is None
    with pytest.raises(InputError):
        library_mapping(["car"])


def _tiny_set(tmp_path: Path) -> Path:
    """Three frames: 1 and 2 revisit frame 0 (2 with a person that must not count), 3 elsewhere."""
    root = tmp_path / "set"
    (root / "images").mkdir(parents=True)
    (root / "labels").mkdir()
    import cv2

    frames = {
        "v00_p0.png": ["0 0.30 0.30 0.10 0.10", "2 0.70 0.60 0.20 0.10"],
        "v00_p1.png": ["4 0.50 0.50 0.30 0.30"],
        "v01_p0.png": ["0 0.31 0.30 0.10 0.10", "2 0.70 0.61 0.20 0.10", "1 0.5 0.5 0.05 0.05"],
        "v01_p1.png": ["4 0.10 0.10 0.10 0.10"],
    }
    for name, lines in frames.items():
        cv2.imwrite(str(root / "images" / name), np.zeros((48, 64, 3), np.uint8))
        (root / "labels" / name.replace(".png", ".txt")).write_text("\n".join(lines) + "\n")
    (root / "dataset.yaml").write_text(yaml.safe_dump({"names": ["car", "person", "bench", "animal", "tree"]}))
    (root / "truth.csv").write_text("image,reference,footprint_iou,loop\nv01_p0.png,v00_p0.png,0.7,1\n"
                                    "v01_p1.png,v00_p1.png,0.5,1\n")
    return root


def test_loop_command_objects_with_oracle_labels_end_to_end(tmp_path):
    root = _tiny_set(tmp_path)
    out = tmp_path / "out"
    code = runtime_main(["loop", "--method", "objects", "--labels", str(root / "labels"), "--names", str(root / "dataset.yaml"),
                         "--library", str(SYNTH_LIBRARY), "--images", str(root / "images"), "--truth", str(root / "truth.csv"),
                         "--out", str(out), "--quiet"])
    assert code == 0
    with (out / "loops.csv").open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert [row["image"].rsplit("/", 1)[-1] for row in rows] == ["v00_p0.png", "v00_p1.png", "v01_p0.png", "v01_p1.png"]
    # The person of v01_p0 is dynamic: the signature stays bench:1,car:1 and the frame closes the loop with frame 0.
    assert rows[2]["signature"] == "bench:1,car:1" and rows[2]["loop"] == "1" and rows[2]["matched_frame"] == "0"
    assert float(rows[2]["similarity"]) > 0.8 and rows[2]["keyframe"] == "0"
    # v01_p1 has the same signature as v00_p1 but its tree is elsewhere: no loop, a new key frame.
    assert rows[3]["loop"] == "0" and rows[3]["matched_frame"] == "1" and rows[3]["keyframe"] == "1"
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["positives"] == 2 and metrics["correct"] == 1 and metrics["precision"] == 1.0 and metrics["recall"] == 0.5
    assert (out / "pr_curve.png").stat().st_size > 1000


def test_loop_command_refuses_missing_inputs(tmp_path, capsys):
    root = _tiny_set(tmp_path)
    assert runtime_main(["loop", "--method", "objects", "--images", str(root / "images"), "--out", str(tmp_path / "o")]) == 2
    assert "--model" in capsys.readouterr().err
    assert runtime_main(["loop", "--method", "fused", "--labels", str(root / "labels"), "--images", str(root / "images"),
                         "--out", str(tmp_path / "o")]) == 2
    assert "--siamese-model" in capsys.readouterr().err
    assert runtime_main(["loop", "--images", str(root / "images")]) == 2
    assert "--model" in capsys.readouterr().err
