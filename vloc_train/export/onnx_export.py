"""Export a VlocModule's network to ONNX (dynamic batch, vloc metadata) and verify it.

The exported graph is ``module.export_model()`` (eval mode, BatchNorm fused) on
``module.export_example_input()``. ``metadata_props`` = the module's own
``export_metadata()`` plus ``vloc_task``, ``input_size``, ``input_format``,
``exported_from`` and ``vloc_format_version``, which the runtime's ``load_onnx`` checks.
"""

from __future__ import annotations

import copy
import io
import json
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import torch
from torch import nn
from vloc_runtime.formats import atomic_write_bytes
from vloc_runtime.model import FORMAT_VERSION, load_onnx
from vloc_runtime.subcommands import CommandError

from vloc_train.lit.base import VlocModule

MIN_OPSET = 17
INPUT_NAME = "images"
DEFAULT_INPUT_FORMAT = {"layout": "NCHW", "channels": "RGB", "range": "0-1"}
DEFAULT_MAX_STRIDE = 32  # the YOLO-family backbones' deepest feature map; modules without "strides" metadata


@dataclass(frozen=True)
class ExportResult:
    path: Path
    metadata: dict[str, str]
    max_abs_diff: float | None = None


def _export_network(module: VlocModule, image_size: tuple[int, int] | None = None) -> tuple[nn.Module, torch.Tensor]:
    """The fused eval network and a batch-1 example input (at ``image_size`` (h, w) if given)."""
    # A deep copy keeps fusing and eval() from touching the module that is still training/testing.
    exported = copy.deepcopy(module).cpu()
    network = exported.export_model().cpu().eval()
    example = exported.export_example_input(1).cpu()
    if image_size is not None:
        example = torch.rand((1, example.shape[1], int(image_size[0]), int(image_size[1])), dtype=example.dtype)
    return network, example


def max_stride(module: VlocModule) -> int:
    """The largest stride of the module's network (its ``strides`` export metadata), else 32."""
    strides = module.export_metadata().get("strides")
    if isinstance(strides, str):
        strides = json.loads(strides)
    return int(max(strides)) if strides else DEFAULT_MAX_STRIDE


def parse_image_size(value: Any, stride: int, field: str = "export.imgsz") -> tuple[int, int] | None:
    """``value`` = None, one int (square) or [height, width] -> (h, w); each a positive multiple of ``stride``.

    Raises CommandError naming ``field`` otherwise (the exported graph has a fixed spatial
    size, and the network's feature maps must tile it exactly).
    """
    if value is None:
        return None
    if isinstance(value, str) and value.strip().lower() in ("", "null", "none"):
        return None
    items = list(value) if isinstance(value, Sequence) and not isinstance(value, str) else [value]
    if len(items) == 1:
        items = items * 2
    try:
        size = tuple(int(item) for item in items)
    except (TypeError, ValueError):
        size = ()
    if len(size) != 2 or any(str(item).strip() != str(number) for item, number in zip(items, size)):
        raise CommandError(f"{field} must be one int or [height, width], got {value!r}")
    bad = [number for number in size if number <= 0 or number % stride]
    if bad:
        raise CommandError(f"{field} {list(size)}: {bad[0]} is not a positive multiple of the network's largest stride {stride}")
    return size


def build_metadata(module: VlocModule, example: torch.Tensor, exported_from: dict[str, str]) -> dict[str, str]:
    metadata: dict[str, str] = {"input_format": json.dumps(DEFAULT_INPUT_FORMAT)}
    for key, value in module.export_metadata().items():
        metadata[key] = value if isinstance(value, str) else json.dumps(value)
    # The contract keys come last so no module can override them by accident; input_size is
    # the size the graph was traced at, which is what the runtime must resize to.
    metadata["input_size"] = json.dumps([int(example.shape[-2]), int(example.shape[-1])])
    metadata["vloc_task"] = module.task
    metadata["vloc_format_version"] = str(FORMAT_VERSION)
    metadata["exported_from"] = json.dumps(exported_from, sort_keys=True)
    return metadata


def _to_onnx_bytes(network: nn.Module, example: torch.Tensor, output_names: list[str], opset: int) -> bytes:
    dynamic_axes = {INPUT_NAME: {0: "batch"}, **{name: {0: "batch"} for name in output_names}}
    buffer = io.BytesIO()
    with warnings.catch_warnings():
        # The TorchScript exporter is deprecated but exports these CNNs exactly and in a
        # second, where the torch.export path takes several; it is the fallback below.
        warnings.simplefilter("ignore")
        try:
            torch.onnx.export(
                network, (example,), buffer, input_names=[INPUT_NAME], output_names=output_names,
                dynamic_axes=dynamic_axes, opset_version=opset, dynamo=False,
            )  # fmt: skip
        except Exception:
            buffer = io.BytesIO()
            torch.onnx.export(
                network, (example,), buffer, input_names=[INPUT_NAME], output_names=output_names,
                dynamic_axes=dynamic_axes, opset_version=opset, dynamo=True, verbose=False,
                # weights inside the model bytes: no <uuid>.data file left in the working directory
                external_data=False,
            )  # fmt: skip
    return buffer.getvalue()


def export_onnx(
    module: VlocModule, out: str | Path, opset: int = MIN_OPSET, exported_from: dict[str, str] | None = None,
    image_size: tuple[int, int] | None = None,
) -> ExportResult:
    """Write ``module``'s network to ``out`` atomically; returns the path and the metadata written.

    ``image_size`` (h, w) exports at another input size than the module's own (fully
    convolutional networks; vloc-bench uses it for its ``bench.imgsz`` sweep).
    """
    if opset < MIN_OPSET:
        raise CommandError(f"export.opset must be >= {MIN_OPSET}, got {opset}")
    if not module.task:
        raise CommandError(f"{type(module).__name__} sets no task; it cannot be exported")
    network, example = _export_network(module, image_size)
    output_names = module.export_output_names()
    model_proto = onnx.load_from_string(_to_onnx_bytes(network, example, output_names, opset))
    metadata = build_metadata(module, example, exported_from or {})
    del model_proto.metadata_props[:]
    for key, value in metadata.items():
        entry = model_proto.metadata_props.add()
        entry.key, entry.value = key, value
    model_proto.doc_string = f"vloc {module.task} model ({type(module).__name__})"
    onnx.checker.check_model(model_proto)
    out = Path(out)
    atomic_write_bytes(out, model_proto.SerializeToString())
    return ExportResult(path=out, metadata=metadata)


@torch.no_grad()
def onnx_difference(
    module: VlocModule, path: str | Path, batches: int = 3, batch_size: int = 2, seed: int = 0
) -> tuple[float, float]:
    """(max |torch - onnxruntime|, the same scaled per output by max(1, its largest |torch| value)).

    Fresh random inputs, a batch size other than the export's. The scaled figure is what a
    tolerance should judge: float32 rounding grows with magnitude, and trained networks emit
    box coordinates in pixels and segmentation logits in the tens, next to scores near 1.
    """
    onnx_model = load_onnx(path, module.task)
    network, example = _export_network(module, onnx_model.input_size)
    generator = torch.Generator().manual_seed(seed)
    worst, worst_scaled = 0.0, 0.0
    for _ in range(batches):
        inputs = torch.rand((batch_size, *example.shape[1:]), generator=generator, dtype=example.dtype)
        expected = network(inputs)
        expected_list = list(expected) if isinstance(expected, list | tuple) else [expected]
        actual = onnx_model.run(inputs.numpy())
        if len(actual) != len(expected_list):
            raise CommandError(f"{path}: onnxruntime gives {len(actual)} outputs, PyTorch {len(expected_list)}")
        for reference, candidate in zip(expected_list, actual, strict=True):
            reference_array = reference.detach().cpu().numpy().astype(np.float64)
            if reference_array.shape != candidate.shape:
                raise CommandError(f"{path}: output shape {candidate.shape} from onnxruntime, {reference_array.shape} from PyTorch")
            difference = float(np.max(np.abs(reference_array - candidate.astype(np.float64)), initial=0.0))
            magnitude = max(1.0, float(np.max(np.abs(reference_array), initial=0.0)))
            worst, worst_scaled = max(worst, difference), max(worst_scaled, difference / magnitude)
    return worst, worst_scaled


def verify_onnx(
    module: VlocModule, path: str | Path, batches: int = 3, batch_size: int = 2, seed: int = 0
) -> float:
    """Max |torch - onnxruntime| over all outputs on fresh random inputs (batch != export batch)."""
    return onnx_difference(module, path, batches, batch_size, seed)[0]


def describe(metadata: dict[str, Any]) -> str:
    return ", ".join(f"{key}={value}" for key, value in sorted(metadata.items()))
