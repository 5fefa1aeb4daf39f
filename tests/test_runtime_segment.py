"""Export and runtime parity of the YOLOv5 multi-task family: ONNX vs PyTorch, runtime vs training side."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import onnx
import pytest
import torch
from vloc_runtime.cli import main as runtime_main
from vloc_runtime.segmentation import Segmenter
from vloc_runtime.subcommands import CommandError

from vloc_train.cli.metrics import main as metrics_main
from vloc_train.export.onnx_export import export_onnx, verify_onnx
from vloc_train.lit.segment import SegmentationModule

sys.path.insert(0, str(Path(__file__).parent))
from test_segmentation_datamodule import BOX_NAMES, CLASS_NAMES, make_dataset  # noqa: E402

INPUT = [64, 96]


def _module(head: str = "psp", det_classes: int = 2, seg_classes: int = 3, **kwargs) -> SegmentationModule:
    torch.manual_seed(0)
    module = SegmentationModule(seg_classes=seg_classes, det_classes=det_classes, class_names=CLASS_NAMES[:seg_classes] if seg_classes else None,
                                box_names=BOX_NAMES[:det_classes] if det_classes else None,
                                palette=[[90, 90, 90], [220, 30, 30], [30, 40, 220]], scale="n", head=head,
                                head_channels=32, input_size=INPUT, **kwargs)
    # non-trivial BatchNorm statistics so fusion and the exported graph are really exercised
    generator = torch.Generator().manual_seed(1)
    for layer in module.modules():
        if isinstance(layer, torch.nn.BatchNorm2d):
            layer.running_mean.copy_(torch.rand(layer.num_features, generator=generator) * 0.2 - 0.1)
            layer.running_var.copy_(torch.rand(layer.num_features, generator=generator) * 0.5 + 0.75)
    # a louder classifier so random weights already predict several classes across the image
    if module.network.segment is not None:
        classifiers = [m for m in module.network.segment.modules() if isinstance(m, torch.nn.Conv2d) and m.out_channels == seg_classes]
        classifier = classifiers[0]  # the main classifier (PSPNet lists its auxiliary one after it)
        classifier.weight.data.mul_(30.0)
        # centre each class's logit on a sample image, so the argmax follows spatial detail, not the bias
        ramp = torch.linspace(0, 1, INPUT[1]).expand(1, 3, INPUT[0], INPUT[1]).clone()
        ramp[:, 1] = torch.linspace(1, 0, INPUT[0])[:, None]
        module.eval()
        with torch.no_grad():
            classifier.bias.data -= module.network(ramp)["seg"].mean(dim=(0, 2, 3))
    # objectness up so random weights still give a few hundred boxes above the threshold
    if module.network.detect is not None:
        for predictor in module.network.detect.predictors:
            predictor.bias.data.view(3, -1)[:, 4] = 1.0
    return module.eval()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    # 72x100 images: the network runs at 64x96, so the runtime really resizes both ways
    return make_dataset(tmp_path_factory.mktemp("segdata"), {"test": 2}, size=(72, 100))


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> tuple[SegmentationModule, Path]:
    """One multi-task PSPNet model exported once for the runtime tests."""
    module = _module("psp", conf_threshold=0.2)
    return module, export_onnx(module, tmp_path_factory.mktemp("onnx") / "m.onnx").path


@pytest.mark.parametrize("head", ["psp", pytest.param("deeplabv3p", marks=pytest.mark.slow), pytest.param("bisenetv2", marks=pytest.mark.slow)])
def test_onnx_matches_pytorch_for_every_head(tmp_path: Path, head: str) -> None:
    module = _module(head)
    result = export_onnx(module, tmp_path / f"{head}.onnx")
    assert verify_onnx(module, result.path, batches=1, batch_size=2) < 1e-3
    model = onnx.load(str(result.path))
    metadata = {entry.key: entry.value for entry in model.metadata_props}
    assert metadata["vloc_task"] == "segment"
    assert json.loads(metadata["class_names"]) == CLASS_NAMES
    assert json.loads(metadata["box_class_names"]) == BOX_NAMES
    assert json.loads(metadata["palette"])[1] == [220, 30, 30]
    assert json.loads(metadata["ignore_index"]) == 255
    assert json.loads(metadata["input_size"]) == INPUT
    assert metadata["nms"] == "soft" and float(metadata["soft_nms_sigma"]) == 0.5
    assert [o.name for o in model.graph.output] == ["detections", "seg_logits"]


def test_runtime_matches_training_side_pixels_and_boxes(exported, dataset: Path) -> None:
    module, path = exported
    segmenter = Segmenter(path)
    agreeing = total = 0
    box_count = matched = 0
    for image_path in sorted((dataset / "images" / "test").glob("*.png")):
        image = cv2.imread(str(image_path))
        reference_ids, reference_boxes = module.predict_image(image)
        result = segmenter(image)
        assert result.class_ids.shape == image.shape[:2] and result.colour.shape == image.shape
        agreeing += int((result.class_ids == reference_ids).sum())
        total += reference_ids.size
        assert len(result.boxes) == len(reference_boxes)
        if len(reference_boxes):
            # The same boxes up to float noise. Random weights give a hundred heavily overlapping
            # boxes, where float32 (torch) vs float64 (numpy) soft-NMS can swap a near-tie, so a
            # few boxes may differ; the hand-made case below checks the algorithm exactly.
            gaps = np.abs(result.boxes[:, None, :] - reference_boxes[None, :, :]).max(axis=2)
            matched += int((gaps.min(axis=1) < 0.1).sum())
        box_count += len(reference_boxes)
    assert len(np.unique(reference_ids)) > 1  # a real test: more than one class predicted
    assert box_count > 0 and matched / box_count >= 0.95
    assert agreeing / total >= 0.999


def test_class_id_output_option(tmp_path: Path, dataset: Path) -> None:
    module = _module("bisenetv2", det_classes=0, export_seg_output="class_ids")
    path = export_onnx(module, tmp_path / "ids.onnx").path
    assert [o.name for o in onnx.load(str(path)).graph.output] == ["seg_class_ids"]
    segmenter = Segmenter(path)
    image = cv2.imread(str(sorted((dataset / "images" / "test").glob("*.png"))[0]))
    tensor, context = segmenter.preprocess(image)
    ids = segmenter.class_ids_at_input(segmenter.infer(tensor))
    with torch.no_grad():
        expected = module.network(torch.from_numpy(tensor))["seg"].argmax(1)[0].numpy()
    assert (ids == expected).mean() >= 0.999
    assert segmenter(image).boxes.shape == (0, 6)


def test_segment_command_writes_masks_that_score(tmp_path: Path, exported, dataset: Path, capsys) -> None:
    path = exported[1]
    out = tmp_path / "out"
    assert runtime_main(["segment", "--model", str(path), "--images", str(dataset / "images" / "test"), "--out", str(out)]) == 0
    masks = sorted((out / "masks").glob("*.png"))
    assert len(masks) == 2 and cv2.imread(str(masks[0]), cv2.IMREAD_UNCHANGED).shape == (72, 100)
    assert len(list((out / "colour").glob("*.png"))) == 2
    boxes = json.loads((out / "boxes.json").read_text())
    assert set(boxes) == {p.name for p in (dataset / "images" / "test").glob("*.png")}
    capsys.readouterr()
    assert metrics_main(["segmentation", "--gt", str(dataset / "masks" / "test"), "--pred", str(out / "masks"),
                         "--classes", str(dataset / "dataset.yaml")]) == 0
    scores = json.loads(capsys.readouterr().out)
    assert 0.0 <= scores["miou"] <= 1.0 and scores["num_images"] == 2


def test_wrong_task_model_is_refused(tmp_path: Path, exported) -> None:
    path = exported[1]
    model = onnx.load(str(path))
    for entry in model.metadata_props:
        if entry.key == "vloc_task":
            entry.value = "siamese"
    onnx.save(model, str(tmp_path / "other.onnx"))
    with pytest.raises(CommandError, match="needs a 'segment' model"):
        Segmenter(tmp_path / "other.onnx")
    assert runtime_main(["segment", "--model", str(tmp_path / "missing.onnx"), "--images", str(tmp_path), "--out", str(tmp_path / "o")]) == 2


def test_runtime_box_postprocessing_matches_training_side_soft_nms() -> None:
    from vloc_runtime.segmentation import postprocess_detections

    from vloc_train.lit.segment import detections_from_decoded

    # (cx, cy, w, h, obj, cls0, cls1): two overlapping class-0 boxes, one class-1 box on top of them
    raw = np.array([
        [50, 50, 40, 40, 0.9, 0.9, 0.1],
        [55, 52, 40, 40, 0.8, 0.9, 0.1],
        [52, 50, 40, 40, 0.7, 0.1, 0.9],
        [150, 150, 20, 30, 0.6, 0.8, 0.2],
    ], dtype=np.float32)
    runtime = postprocess_detections(raw, (2.0, 0.5), conf_threshold=0.05, soft=True, sigma=0.5)
    reference = detections_from_decoded(torch.from_numpy(raw)[None], 0.05, 0.45, soft=True, sigma=0.5)[0].numpy()
    reference = reference[reference[:, 4] > 0.05]
    reference[:, [0, 2]] *= 2.0
    reference[:, [1, 3]] *= 0.5
    assert np.allclose(runtime, reference, atol=1e-4)
    # soft-NMS decays the second class-0 box by exp(-IoU^2 / 0.5) instead of removing it
    iou = (35 * 38) / (2 * 1600 - 35 * 38)
    assert runtime[:, 4].tolist() == pytest.approx([0.81, 0.72 * np.exp(-iou**2 / 0.5), 0.63, 0.48], abs=1e-5) or \
        sorted(runtime[:, 4].tolist(), reverse=True) == pytest.approx(sorted([0.81, 0.72 * np.exp(-iou**2 / 0.5), 0.63, 0.48], reverse=True), abs=1e-5)
    standard = postprocess_detections(raw, (1.0, 1.0), conf_threshold=0.05, iou_threshold=0.45, soft=False)
    assert len(standard) == 3  # the overlapping class-0 box is removed; the class-1 box survives
