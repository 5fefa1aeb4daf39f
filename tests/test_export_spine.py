"""Generic ONNX export: metadata contract, dynamic batch, opset, atomic write, runtime refusals."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from spine_fixtures import TinyDetectModule, TinyModule
from vloc_runtime.model import FORMAT_VERSION, load_onnx
from vloc_runtime.subcommands import CommandError

from vloc_train.export.onnx_export import MIN_OPSET, export_onnx, verify_onnx


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[TinyModule, Path]:
    torch.manual_seed(0)
    module = TinyModule()
    path = tmp_path_factory.mktemp("export") / "tiny.onnx"
    export_onnx(module, path, exported_from={"config_hash": "abc123", "git_sha": "deadbeef"})
    return module, path


def test_metadata_contract(exported: tuple[TinyModule, Path]) -> None:
    _, path = exported
    proto = onnx.load(str(path))
    metadata = {entry.key: entry.value for entry in proto.metadata_props}
    assert metadata["vloc_task"] == "siamese"
    assert metadata["vloc_format_version"] == str(FORMAT_VERSION)
    assert json.loads(metadata["input_size"]) == [16, 16]
    assert json.loads(metadata["input_format"])["channels"] == "RGB"
    assert json.loads(metadata["exported_from"]) == {"config_hash": "abc123", "git_sha": "deadbeef"}
    assert metadata["threshold"] == "0.5"  # the module's own export_metadata
    assert all(isinstance(value, str) for value in metadata.values())
    assert max(entry.version for entry in proto.opset_import if entry.domain in ("", "ai.onnx")) >= MIN_OPSET


def test_dynamic_batch_and_parity(exported: tuple[TinyModule, Path]) -> None:
    module, path = exported
    model = load_onnx(path, "siamese")
    assert model.output_names == ["score"]
    for batch in (1, 3, 7):
        assert model.run(np.random.default_rng(batch).random((batch, 3, 16, 16), dtype=np.float32))[0].shape == (batch,)
    assert verify_onnx(module, path, batches=2, batch_size=4) <= 1e-5


def test_verification_catches_a_different_network(exported: tuple[TinyModule, Path]) -> None:
    _, path = exported
    other = TinyModule()
    with torch.no_grad():
        for parameter in other.parameters():
            parameter.add_(0.5)
    assert verify_onnx(other, path) > 1e-3


def test_export_at_another_input_size(tmp_path: Path) -> None:
    path = export_onnx(TinyModule(), tmp_path / "big.onnx", image_size=(32, 48)).path
    model = load_onnx(path, "siamese")
    assert model.input_size == (32, 48)
    assert model.session.get_inputs()[0].shape[2:] == [32, 48]


def test_export_refuses_low_opset(tmp_path: Path) -> None:
    with pytest.raises(CommandError, match="opset"):
        export_onnx(TinyModule(), tmp_path / "x.onnx", opset=13)
    assert not list(tmp_path.iterdir())


def test_runtime_refuses_other_task_and_foreign_files(exported: tuple[TinyModule, Path], tmp_path: Path) -> None:
    _, path = exported
    with pytest.raises(CommandError, match="'siamese' model, but this pipeline needs a 'detect' model"):
        load_onnx(path, "detect")
    detect_path = export_onnx(TinyDetectModule(), tmp_path / "detect.onnx").path
    assert load_onnx(detect_path, "detect").task == "detect"
    # A plain ONNX file (no vloc metadata), as any other exporter writes it.
    plain = tmp_path / "plain.onnx"
    torch.onnx.export(torch.nn.Linear(4, 2), (torch.rand(1, 4),), str(plain), dynamo=False)
    with pytest.raises(CommandError, match="no vloc metadata"):
        load_onnx(plain, "siamese")
    # A future format version.
    proto = onnx.load(str(path))
    for entry in proto.metadata_props:
        if entry.key == "vloc_format_version":
            entry.value = str(FORMAT_VERSION + 1)
    future = tmp_path / "future.onnx"
    onnx.save(proto, str(future))
    with pytest.raises(CommandError, match="newer than this runtime"):
        load_onnx(future, "siamese")
    garbage = tmp_path / "garbage.onnx"
    garbage.write_bytes(b"not a model")
    with pytest.raises(CommandError, match="not a readable ONNX model"):
        load_onnx(garbage, "siamese")
    with pytest.raises(CommandError, match="not found"):
        load_onnx(tmp_path / "missing.onnx", "siamese")


def test_failed_export_keeps_the_previous_file(exported: tuple[TinyModule, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _, path = exported
    target = tmp_path / "model.onnx"
    target.write_bytes(path.read_bytes())
    before = target.read_bytes()

    def broken_serialise(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(onnx.ModelProto, "SerializeToString", broken_serialise)
    with pytest.raises(RuntimeError, match="disk full"):
        export_onnx(TinyModule(), target)
    assert target.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["model.onnx"]


def test_runtime_info_prints_the_metadata(exported: tuple[TinyModule, Path], capsys: pytest.CaptureFixture[str]) -> None:
    from vloc_runtime.cli import main as runtime_main

    _, path = exported
    assert runtime_main(["info", "--model", str(path), "--json"]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert shown["metadata"]["vloc_task"] == "siamese" and shown["metadata"]["input_size"] == [16, 16]
    assert shown["inputs"][0]["name"] == "images" and shown["inputs"][0]["shape"][0] == "batch"
    assert runtime_main(["info", "--model", str(path), "--task", "siamese"]) == 0
    assert "vloc siamese model, format version 1" in capsys.readouterr().out
