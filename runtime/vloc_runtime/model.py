"""Loading exported vloc ONNX files: metadata checks, parsed metadata, one-call inference.

Every vloc export carries ``metadata_props`` (DESIGN.md, "ONNX contract"). A pipeline
asks for the task it serves; a file of another task, of a newer format, or without vloc
metadata at all is refused with a one-line :class:`CommandError` before any inference.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vloc_runtime.subcommands import CommandError

FORMAT_VERSION = 1
TASK_KEY = "vloc_task"
VERSION_KEY = "vloc_format_version"
REQUIRED_KEYS = (TASK_KEY, VERSION_KEY, "input_size", "input_format")


def parse_metadata(raw: dict[str, str]) -> dict[str, Any]:
    """metadata_props values are strings; JSON ones (lists, dicts, numbers) are decoded."""
    parsed: dict[str, Any] = {}
    for key, value in raw.items():
        try:
            parsed[key] = json.loads(value)
        except (json.JSONDecodeError, TypeError):
            parsed[key] = value
    return parsed


@dataclass
class OnnxModel:
    """An onnxruntime session with the file's vloc metadata."""

    path: Path
    session: Any  # onnxruntime.InferenceSession
    metadata: dict[str, Any]
    raw_metadata: dict[str, str] = field(default_factory=dict)

    @property
    def task(self) -> str:
        return str(self.metadata[TASK_KEY])

    @property
    def input_size(self) -> tuple[int, int]:
        """(height, width) the network was exported at."""
        height, width = self.metadata["input_size"]
        return int(height), int(width)

    @property
    def input_name(self) -> str:
        return self.session.get_inputs()[0].name

    @property
    def output_names(self) -> list[str]:
        return [output.name for output in self.session.get_outputs()]

    def run(self, inputs: np.ndarray | dict[str, np.ndarray]) -> list[np.ndarray]:
        """Run the network; a bare array feeds the (single) input. Returns all outputs in order."""
        feed = inputs if isinstance(inputs, dict) else {self.input_name: inputs}
        feed = {name: np.ascontiguousarray(array, dtype=np.float32) for name, array in feed.items()}
        return list(self.session.run(None, feed))


def read_metadata(path: str | os.PathLike) -> dict[str, str]:
    """The raw metadata_props of an ONNX file, read through onnxruntime (no onnx package needed)."""
    return dict(_open_session(Path(path)).get_modelmeta().custom_metadata_map)


def _open_session(path: Path, providers: list[str] | None = None, threads: int | None = None) -> Any:
    import onnxruntime as ort

    if not path.is_file():
        raise CommandError(f"{path}: ONNX file not found")
    options = ort.SessionOptions()
    options.log_severity_level = 3  # onnxruntime's warnings are not the user's problem
    if threads is not None:
        options.intra_op_num_threads = int(threads)
        options.inter_op_num_threads = 1
    try:
        return ort.InferenceSession(str(path), sess_options=options, providers=providers or ["CPUExecutionProvider"])
    except Exception as error:  # onnxruntime raises its own Fail/InvalidGraph types
        first_line = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise CommandError(f"{path}: not a readable ONNX model ({first_line})") from error


def load_onnx(
    path: str | os.PathLike, expected_task: str | None, providers: list[str] | None = None, threads: int | None = None
) -> OnnxModel:
    """Open ``path`` for a pipeline serving ``expected_task`` (None: any vloc task).

    ``threads`` caps onnxruntime's intra-op threads (None: its default, all cores).

    Raises CommandError when the file is missing, unreadable, carries no vloc metadata,
    belongs to another task, or has a format version this runtime does not know.
    """
    path = Path(path)
    session = _open_session(path, providers, threads)
    raw = dict(session.get_modelmeta().custom_metadata_map)
    missing = [key for key in REQUIRED_KEYS if key not in raw]
    if TASK_KEY not in raw:
        raise CommandError(f"{path}: no vloc metadata ('{TASK_KEY}' missing); export the model with vloc-export")
    if missing:
        raise CommandError(f"{path}: incomplete vloc metadata, missing {', '.join(missing)}")
    metadata = parse_metadata(raw)
    try:
        version = int(metadata[VERSION_KEY])
    except (TypeError, ValueError):
        raise CommandError(f"{path}: {VERSION_KEY} must be an integer, got {raw[VERSION_KEY]!r}") from None
    if version > FORMAT_VERSION:
        raise CommandError(f"{path}: {VERSION_KEY} {version} is newer than this runtime supports ({FORMAT_VERSION}); upgrade vloc-runtime")
    if expected_task is not None and metadata[TASK_KEY] != expected_task:
        raise CommandError(f"{path}: a '{metadata[TASK_KEY]}' model, but this pipeline needs a '{expected_task}' model")
    size = metadata["input_size"]
    if not (isinstance(size, list) and len(size) == 2 and all(isinstance(v, int) and v > 0 for v in size)):
        raise CommandError(f"{path}: input_size must be [height, width] in pixels, got {raw['input_size']!r}")
    return OnnxModel(path=path, session=session, metadata=metadata, raw_metadata=raw)
