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


def _write_sequence(folder: Path, images: list[np.ndarray]) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for index, image in enumerate(images):
        cv2.imwrite(str(folder / f"frame_{index:04d}.png"), image)
    return folder


def test_loop_says_which_pass_was_matched_against_which(exported, tmp_path: Path) -> None:
    _, path = exported
    frames = _textures(6, 4)
    learning = _write_sequence(tmp_path / "loop" / "learning" / "images", frames)
    localization = _write_sequence(tmp_path / "loop" / "localization" / "images", [frames[2], frames[5]])
    alone = run_runtime("loop", "--model", str(path), "--images", str(learning), "--min-gap", "2", "--threshold", "1e-4")
    assert alone.returncode == 0, alone.stderr
    assert f"{learning}" in alone.stderr and "earlier frames of the same folder" in alone.stderr and "--database" in alone.stderr
    assert {row["matched_against"] for row in csv.DictReader(alone.stdout.splitlines())} == {str(learning)}
    mapped = run_runtime("loop", "--model", str(path), "--images", str(localization), "--database", str(learning), "--threshold", "1e-4")
    assert mapped.returncode == 0, mapped.stderr
    line = next(line for line in mapped.stderr.splitlines() if "against" in line)
    assert line.index(str(localization)) < line.index(str(learning)) and "2 frames" in line and "6 map images" in line
    rows = list(csv.DictReader(mapped.stdout.splitlines()))
    assert [row["matched_against"] for row in rows] == [str(learning)] * 2
    assert [int(row["best_keyframe"]) for row in rows] == [2, 5]


def test_top_k_against_a_map_ranks_every_map_image(exported, tmp_path: Path) -> None:
    _, path = exported
    frames = _textures(6, 5)
    learning = _write_sequence(tmp_path / "learning", frames)
    localization = _write_sequence(tmp_path / "localization", [frames[4], frames[0], frames[3]])
    out = tmp_path / "top3.csv"
    result = run_runtime("loop", "--model", str(path), "--images", str(localization), "--database", str(learning), "--top-k", "3",
                         "--threshold", "1e-4", "--out", str(out))  # fmt: skip
    assert result.returncode == 0, result.stderr
    rows = list(csv.DictReader(out.open()))
    assert list(rows[0]) == ["frame", "image", "rank", "keyframe", "keyframe_image", "distance", "loop", "matched_against"]
    assert [(int(r["frame"]), int(r["rank"])) for r in rows] == [(f, k) for f in range(3) for k in (1, 2, 3)]
    # Independent reference: the embed command's embeddings and vloc_runtime's distance, fully sorted.
    from vloc_runtime.embedding import embedding_distance

    for name, folder in (("map", learning), ("queries", localization)):
        embedded = run_runtime("embed", "--model", str(path), "--images", str(folder), "--out", str(tmp_path / f"{name}.npy"), "--quiet")
        assert embedded.returncode == 0, embedded.stderr
    database, queries = np.load(tmp_path / "map.npy"), np.load(tmp_path / "queries.npy")
    for frame, query in enumerate(queries):
        distances = embedding_distance(query, database, "euclidean")
        expected = np.argsort(distances, kind="stable")[:3]
        got = [r for r in rows if int(r["frame"]) == frame]
        assert [int(r["keyframe"]) for r in got] == list(expected)
        np.testing.assert_allclose([float(r["distance"]) for r in got], distances[expected], rtol=1e-4, atol=1e-6)
        assert Path(got[0]["keyframe_image"]) == learning / f"frame_{expected[0]:04d}.png"
    assert [int(r["keyframe"]) for r in rows if r["rank"] == "1"] == [4, 0, 3]
    assert [r["loop"] for r in rows if r["rank"] == "1"] == ["1", "1", "1"]
    assert all(r["loop"] == "0" for r in rows if r["rank"] != "1")


def test_top_k_over_a_sequence_keeps_the_frame_gap_and_agrees_with_the_default(exported, tmp_path: Path) -> None:
    _, path = exported
    frames = _textures(8, 6)
    images = _write_sequence(tmp_path / "images", frames + frames[:3])
    arguments = ["loop", "--model", str(path), "--images", str(images), "--min-gap", "4", "--keyframe-every", "2", "--threshold", "1e-4"]
    default = run_runtime(*arguments)
    ranked = run_runtime(*arguments, "--top-k", "2")
    assert default.returncode == 0 and ranked.returncode == 0, default.stderr + ranked.stderr
    best = list(csv.DictReader(default.stdout.splitlines()))
    rows = list(csv.DictReader(ranked.stdout.splitlines()))
    for frame in range(11):
        got = [r for r in rows if int(r["frame"]) == frame]
        searchable = [k for k in range(0, frame - 4 + 1) if k % 2 == 0]
        if not searchable:  # nothing stored 4 frames back yet: one row saying so
            assert len(got) == 1 and got[0]["rank"] == "0" and got[0]["keyframe"] == "-1" and got[0]["loop"] == "0"
            continue
        assert len(got) == min(2, len(searchable)) and all(int(r["keyframe"]) in searchable for r in got)
        assert [float(r["distance"]) for r in got] == sorted(float(r["distance"]) for r in got)
        # Rank 1 is the default command's best keyframe, distance and decision.
        assert int(got[0]["keyframe"]) == int(best[frame]["best_keyframe"])
        assert float(got[0]["distance"]) == pytest.approx(float(best[frame]["distance"]), rel=1e-5)
        assert got[0]["loop"] == best[frame]["loop"]
    assert [int(r["keyframe"]) for r in rows if int(r["frame"]) in (8, 10) and r["rank"] == "1"] == [0, 2]


def test_top_k_must_be_positive(exported, tmp_path: Path) -> None:
    _, path = exported
    images = _write_sequence(tmp_path / "images", _textures(2, 7))
    result = run_runtime("loop", "--model", str(path), "--images", str(images), "--top-k", "0", "--threshold", "1")
    assert result.returncode == 2 and "--top-k" in result.stderr


def _loop_examples(path: Path) -> list[list[str]]:
    """Every ``vloc-runtime loop`` command in a Markdown file's code, continuation lines joined."""
    import shlex

    text = path.read_text().replace("\\\n", " ")
    commands = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if line.startswith("vloc-runtime loop "):
            commands.append(shlex.split(line))
    return commands


@pytest.mark.parametrize("document", ["README.md", "docs/siamese.md"])
def test_documented_flight_examples_use_the_rendered_layout(document: str) -> None:
    """A flight example names the folders the flight preset writes, and matches one pass against the other."""
    from vloc_train.data.synth.presets.flight import PASSES
    from vloc_train.data.synth.trajectories import SCENE_LENGTHS_M

    repo = Path(__file__).resolve().parents[1]
    examples = [command for command in _loop_examples(repo / document) if "flight" in " ".join(command)]
    assert examples, f"{document} has no vloc-runtime loop example over a flight"
    for command in examples:
        options = dict(zip(command[2::2], command[3::2]))
        assert "--database" in options, f"{document}: {' '.join(command)} matches a flight pass against itself"
        folders = [Path(options["--images"]), Path(options["--database"])]
        for folder in folders:
            assert folder.parts[:2] == ("datasets", "flight_small") and folder.name == "images", f"{document}: {folder}"
            assert folder.parts[2] in SCENE_LENGTHS_M and folder.parts[3] in PASSES, f"{document}: {folder}"
        assert folders[0].parts[2] == folders[1].parts[2] and {folders[0].parts[3], folders[1].parts[3]} == set(PASSES)
