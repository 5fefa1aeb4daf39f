"""scripts/bench_deploy.py's INT8 recipe: static QDQ, runtime pre-processing for calibration, float decode tail."""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np
import onnx
import pytest
from detection_toy import make_toy_yolo_dataset
from test_runtime_detect import confident_random_module
from vloc_runtime.detection import Detector
from vloc_runtime.model import load_onnx
from vloc_runtime.subcommands import CommandError

from vloc_train.export.onnx_export import export_onnx

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
from bench_deploy import decode_tail, quantize_int8  # noqa: E402


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("deploy")
    toy = make_toy_yolo_dataset(root / "toy", {"train": 4, "val": 2})
    path = export_onnx(confident_random_module("trim", "gdetect"), root / "model.onnx", image_size=(96, 128)).path
    return path, toy.parent / "images" / "train", toy.parent / "images" / "val"


def test_int8_file_loads_unchanged_with_the_metadata(exported, tmp_path):
    fp32, calibration, val = exported
    int8 = quantize_int8(fp32, tmp_path / "model.int8.onnx", calibration, count=3)
    model = load_onnx(int8, "detect")
    reference = load_onnx(fp32, "detect")
    assert model.metadata["quantization"] == "int8"
    assert model.metadata["calibration"]["count"] == 3 and model.metadata["calibration"]["float_decode_tail"] is True
    assert {k: v for k, v in model.raw_metadata.items() if k not in ("quantization", "calibration")} == reference.raw_metadata
    assert model.input_size == (96, 128)
    graph = onnx.load(str(int8)).graph
    producers = {output: node for node in graph.node for output in node.output}
    assert sum(node.op_type == "QuantizeLinear" for node in graph.node) > 20  # the network is quantized...
    # ...but the decode tail is float: nothing in it is quantized, and the output concat reads float tensors.
    tail = set(decode_tail(onnx.load(str(fp32))))
    assert tail and not any(node.op_type == "QuantizeLinear" and producers.get(node.input[0]) is not None and producers[node.input[0]].name in tail for node in graph.node)
    final = producers["predictions"]
    assert final.op_type == "Concat" and all(producers[name].op_type != "DequantizeLinear" for name in final.input)
    image = cv2.imread(str(sorted(val.iterdir())[0]))
    found, expected = Detector(model)(image), Detector(reference)(image)
    assert len(found) > 0 and len(expected) > 0
    assert np.all(found.boxes_xyxy[:, [0, 2]] <= image.shape[1]) and np.all(found.boxes_xyxy[:, [1, 3]] <= image.shape[0])


def test_missing_or_empty_calibration_folder_is_named(exported, tmp_path):
    fp32, _, _ = exported
    with pytest.raises(CommandError, match=f"{tmp_path / 'nowhere'}: calibration image folder not found"):
        quantize_int8(fp32, tmp_path / "x.onnx", tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CommandError, match=f"{tmp_path / 'empty'}: no calibration images"):
        quantize_int8(fp32, tmp_path / "x.onnx", tmp_path / "empty")
    assert not (tmp_path / "x.onnx").exists()



def test_bench_sizes_are_square_or_height_by_width():
    import argparse

    from bench_positioning import parse_size

    assert parse_size("320") == (320, 320) and parse_size("256x320") == (256, 320) and parse_size("480X640") == (480, 640)
    for bad in ("0", "x320", "256x320x3", "big"):
        with pytest.raises(argparse.ArgumentTypeError):
            parse_size(bad)
