"""The runtime loop-closure pipeline over an exported Siamese branch, in a process without torch."""

from __future__ import annotations

import csv
import subprocess
import sys
import textwrap
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from vloc_train.export.onnx_export import export_onnx, verify_onnx
from vloc_train.lit.siamese import SiameseModule

# Runs vloc-runtime with torch made unimportable: any `import torch` in the runtime fails.
NO_TORCH = textwrap.dedent(
    """
    import sys
    sys.modules["torch"] = None
    sys.modules["vloc_train"] = None
    from vloc_runtime.cli import main
    code = main(sys.argv[1:])
    assert "torch" not in sys.modules or sys.modules["torch"] is None
    sys.exit(code)
    """
)


def run_runtime(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", NO_TORCH, *args], capture_output=True, text=True, timeout=120)


def _textures(count: int, seed: int) -> list[np.ndarray]:
    """Distinct places: a texture over a base colour of its own (an untrained net still tells them apart)."""
    rng = np.random.default_rng(seed)
    images = []
    for index in range(count):
        texture = cv2.resize(rng.integers(0, 120, (5, 5, 3), dtype=np.uint8), (80, 80), interpolation=cv2.INTER_CUBIC)
        base = np.array([(index * 37) % 136, (index * 71) % 136, (index * 113) % 136], dtype=np.uint8)
        images.append(texture + base)
    return images


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> tuple[SiameseModule, Path]:
    torch.manual_seed(0)
    module = SiameseModule(backbone="yolov5", embedding_dim=16, input_size=[64, 64], mean=[0.5, 0.5, 0.5], std=[0.25, 0.25, 0.25])
    # Real BatchNorm statistics (cumulative average over a few batches): fusion is exercised and
    # the untrained embeddings are not saturated, so different places get different embeddings.
    for layer in module.modules():
        if isinstance(layer, torch.nn.BatchNorm2d):
            layer.reset_running_stats()
            layer.momentum = None
    module.train()
    with torch.no_grad():
        for image in _textures(4, 9):
            batch = torch.from_numpy(cv2.resize(image, (64, 64)).transpose(2, 0, 1)[None].astype(np.float32) / 255)
            module.network.embed(torch.cat([batch, torch.rand(3, 3, 64, 64)]))
    module.eval()
    module.distance_threshold.fill_(0.05)
    path = tmp_path_factory.mktemp("onnx") / "siamese.onnx"
    export_onnx(module, path)
    return module, path


def test_export_parity_and_metadata(exported) -> None:
    module, path = exported
    assert verify_onnx(module, path, batches=2, batch_size=3) <= 1e-4
    from vloc_runtime.model import load_onnx

    model = load_onnx(path, "siamese")
    assert model.metadata["embedding_dim"] == 16
    assert model.metadata["distance"] == "euclidean"
    assert model.metadata["distance_threshold"] == pytest.approx(0.05)
    assert model.input_size == (64, 64)
    assert model.metadata["normalisation"]["mean"] == [0.5, 0.5, 0.5]


def test_loop_command_without_torch(exported, tmp_path: Path) -> None:
    module, path = exported
    frames = _textures(10, 1)
    sequence = frames + frames[:4]  # frames 10..13 revisit places 0..3
    images = tmp_path / "images"
    images.mkdir()
    for index, image in enumerate(sequence):
        cv2.imwrite(str(images / f"frame_{index:04d}.png"), image)
    out = tmp_path / "loops.csv"
    result = run_runtime("loop", "--model", str(path), "--images", str(images), "--out", str(out), "--min-gap", "5", "--threshold", "1e-4")
    assert result.returncode == 0, result.stderr
    rows = list(csv.DictReader(out.open()))
    assert [int(row["frame"]) for row in rows] == list(range(14))
    assert all(row["best_keyframe"] == "-1" and row["loop"] == "0" for row in rows[:5])  # nothing 5 frames back yet
    for row in rows[10:]:
        assert int(row["best_keyframe"]) == int(row["frame"]) - 10
        assert float(row["distance"]) < 1e-4 and row["loop"] == "1"
    assert all(row["loop"] == "0" for row in rows[:10])
    # The runtime's distances are the PyTorch model's (preprocessing included).
    from vloc_runtime.embedding import prepare_image

    row = rows[7]
    tensors = [torch.from_numpy(prepare_image(cv2.imread(str(p)), (64, 64))) for p in (row["image"], row["best_keyframe_image"])]
    with torch.no_grad():
        reference = module.network.embed(torch.stack(tensors))
    assert float(row["distance"]) == pytest.approx(float((reference[0] - reference[1]).norm()), rel=1e-3, abs=1e-5)


def test_loop_against_a_map(exported, tmp_path: Path) -> None:
    _, path = exported
    learning, localization = tmp_path / "learning", tmp_path / "localization"
    learning.mkdir()
    localization.mkdir()
    frames = _textures(6, 2)
    for index, image in enumerate(frames):
        cv2.imwrite(str(learning / f"{index:03d}.png"), image)
    for index, source in enumerate([4, 1, 3]):
        cv2.imwrite(str(localization / f"{index:03d}.png"), frames[source])
    result = run_runtime("loop", "--model", str(path), "--images", str(localization), "--database", str(learning), "--threshold", "1e-4")
    assert result.returncode == 0, result.stderr
    rows = list(csv.DictReader(result.stdout.splitlines()))
    assert [int(row["best_keyframe"]) for row in rows] == [4, 1, 3]
    assert all(row["loop"] == "1" for row in rows)


def test_loop_bad_input(exported, tmp_path: Path) -> None:
    _, path = exported
    images = tmp_path / "images"
    images.mkdir()
    (images / "broken.png").write_bytes(b"not a png")
    result = run_runtime("loop", "--model", str(path), "--images", str(images))
    assert result.returncode == 2 and "broken.png" in result.stderr and "decode" in result.stderr
    assert "Traceback" not in result.stderr
    missing = run_runtime("loop", "--model", str(tmp_path / "none.onnx"), "--images", str(images))
    assert missing.returncode == 2 and "not found" in missing.stderr
    empty = tmp_path / "empty"
    empty.mkdir()
    result = run_runtime("loop", "--model", str(path), "--images", str(empty))
    assert result.returncode == 2 and "no images" in result.stderr


def test_loop_refuses_a_model_of_another_task(tmp_path: Path) -> None:
    import onnx
    from onnx import TensorProto, helper

    graph = helper.make_graph(
        [helper.make_node("Identity", ["images"], ["out"])], "g",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, 8, 8])], [helper.make_tensor_value_info("out", TensorProto.FLOAT, [1, 3, 8, 8])],
    )  # fmt: skip
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    for key, value in {"vloc_task": "detect", "vloc_format_version": "1", "input_size": "[8, 8]", "input_format": "{}"}.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    path = tmp_path / "detector.onnx"
    onnx.save(model, str(path))
    images = tmp_path / "images"
    images.mkdir()
    cv2.imwrite(str(images / "a.png"), np.zeros((8, 8, 3), np.uint8))
    result = run_runtime("loop", "--model", str(path), "--images", str(images))
    assert result.returncode == 2 and "siamese" in result.stderr


def test_untrained_export_needs_an_explicit_threshold(tmp_path: Path) -> None:
    module = SiameseModule(backbone="alexnet", embedding_dim=8, input_size=[64, 64])  # never validated: threshold NaN
    path = tmp_path / "untrained.onnx"
    export_onnx(module, path)
    images = tmp_path / "images"
    images.mkdir()
    for index, image in enumerate(_textures(2, 3)):
        cv2.imwrite(str(images / f"{index}.png"), image)
    refused = run_runtime("loop", "--model", str(path), "--images", str(images))
    assert refused.returncode == 2 and "--threshold" in refused.stderr
    accepted = run_runtime("loop", "--model", str(path), "--images", str(images), "--threshold", "0.5", "--min-gap", "1")
    assert accepted.returncode == 0, accepted.stderr
