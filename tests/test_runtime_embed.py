"""``vloc-runtime embed``: a folder of images -> embeddings .npy + index CSV + model info, without torch.

The model is a hand-made ONNX graph (no training, no torch): the embedding of an image is the
mean of each RGB channel of the network input (GlobalAveragePool), so the expected embedding
of every image is computed independently with OpenCV and numpy.
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import cv2
import numpy as np
import pytest

NO_TORCH = textwrap.dedent(
    """
    import sys
    sys.modules["torch"] = None
    sys.modules["vloc_train"] = None
    from vloc_runtime.cli import main
    sys.exit(main(sys.argv[1:]))
    """
)
INPUT_SIZE = (12, 16)  # (height, width)


def run_runtime(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", NO_TORCH, *args], capture_output=True, text=True, timeout=120)


def mean_colour_model(path: Path, threshold: str = "0.05", distance: str = "euclidean") -> Path:
    """(N, 3, h, w) RGB in [0, 1] -> (N, 3) channel means, with the vloc Siamese metadata."""
    import onnx
    from onnx import TensorProto, helper

    height, width = INPUT_SIZE
    graph = helper.make_graph(
        [helper.make_node("GlobalAveragePool", ["images"], ["pooled"]), helper.make_node("Flatten", ["pooled"], ["embedding"], axis=1)],
        "mean_colour",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, ["batch", 3, height, width])],
        [helper.make_tensor_value_info("embedding", TensorProto.FLOAT, ["batch", 3])],
    )  # fmt: skip
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    metadata = {
        "vloc_task": "siamese", "vloc_format_version": "1", "input_size": json.dumps([height, width]), "input_format": "{}",
        "embedding_dim": "3", "distance": distance, "distance_threshold": threshold,
    }  # fmt: skip
    for key, value in metadata.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(model, str(path))
    return path


def expected_embedding(image_bgr: np.ndarray) -> np.ndarray:
    """The runtime's preprocessing (area resize to the input size, RGB, /255), then channel means."""
    height, width = INPUT_SIZE
    resized = cv2.resize(image_bgr, (width, height), interpolation=cv2.INTER_AREA)
    return resized[:, :, ::-1].reshape(-1, 3).astype(np.float64).mean(axis=0) / 255.0


def write_images(folder: Path, count: int, seed: int = 0) -> list[Path]:
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for index in range(count):
        # Different sizes on purpose: each image is resized to the model's input like any frame.
        size = (int(rng.integers(20, 40)), int(rng.integers(24, 48)))
        image = rng.integers(0, 256, (*size, 3), dtype=np.uint8)
        path = folder / f"img_{count - index:03d}.png"  # written in reverse name order
        cv2.imwrite(str(path), image)
        paths.append(path)
    return sorted(paths)


@pytest.fixture()
def model(tmp_path: Path) -> Path:
    return mean_colour_model(tmp_path / "mean_colour.onnx")


def test_embed_writes_embeddings_index_and_info(model: Path, tmp_path: Path) -> None:
    paths = write_images(tmp_path / "images", 7)
    out = tmp_path / "out" / "embeddings.npy"
    result = run_runtime("embed", "--model", str(model), "--images", str(tmp_path / "images"), "--out", str(out), "--batch-size", "3")
    assert result.returncode == 0, result.stderr
    embeddings = np.load(out)
    assert embeddings.dtype == np.float32 and embeddings.shape == (7, 3)
    rows = list(csv.DictReader((tmp_path / "out" / "embeddings.csv").open()))
    assert [int(row["row"]) for row in rows] == list(range(7))
    assert [Path(row["image"]) for row in rows] == paths  # sorted file-name order
    for row, path in zip(embeddings, paths):
        np.testing.assert_allclose(row, expected_embedding(cv2.imread(str(path))), atol=1e-5)
    info = json.loads((tmp_path / "out" / "embeddings.json").read_text())
    assert info["count"] == 7 and info["embedding_dim"] == 3 and info["distance"] == "euclidean"
    assert info["distance_threshold"] == pytest.approx(0.05) and info["input_size"] == list(INPUT_SIZE)
    assert "7 images" in result.stderr


def test_batch_size_does_not_change_the_embeddings(model: Path, tmp_path: Path) -> None:
    write_images(tmp_path / "images", 5, seed=1)
    outputs = []
    for batch in ("1", "64"):
        out = tmp_path / f"e{batch}.npy"
        index = tmp_path / f"index{batch}.csv"
        result = run_runtime("embed", "--model", str(model), "--images", str(tmp_path / "images"), "--out", str(out),
                             "--index", str(index), "--batch-size", batch, "--quiet")  # fmt: skip
        assert result.returncode == 0 and result.stderr == "", result.stderr
        assert index.is_file()
        outputs.append(np.load(out))
    np.testing.assert_allclose(outputs[0], outputs[1], atol=1e-6)


def test_embed_refuses_bad_input(model: Path, tmp_path: Path) -> None:
    images = tmp_path / "images"
    write_images(images, 2)
    wrong_suffix = run_runtime("embed", "--model", str(model), "--images", str(images), "--out", str(tmp_path / "e.txt"))
    assert wrong_suffix.returncode == 2 and ".npy" in wrong_suffix.stderr
    (images / "broken.png").write_bytes(b"not a png")
    broken = run_runtime("embed", "--model", str(model), "--images", str(images), "--out", str(tmp_path / "e.npy"))
    assert broken.returncode == 2 and "broken.png" in broken.stderr and "Traceback" not in broken.stderr
    assert not (tmp_path / "e.npy").exists()
    missing = run_runtime("embed", "--model", str(model), "--images", str(tmp_path / "none"), "--out", str(tmp_path / "e.npy"))
    assert missing.returncode == 2 and "not found" in missing.stderr
    not_siamese = tmp_path / "other.onnx"
    mean_colour_model(not_siamese)
    import onnx

    other = onnx.load(str(not_siamese))
    for entry in other.metadata_props:
        if entry.key == "vloc_task":
            entry.value = "detect"
    onnx.save(other, str(not_siamese))
    refused = run_runtime("embed", "--model", str(not_siamese), "--images", str(images), "--out", str(tmp_path / "e.npy"))
    assert refused.returncode == 2 and "siamese" in refused.stderr
