"""``vloc-runtime info --model M.onnx``: show a file's vloc metadata, inputs and outputs, and check it loads.

Exit code 0 when the file can be served (optionally by the task given with ``--task``),
2 with a one-line reason otherwise.
"""

from __future__ import annotations

import argparse
import json

from vloc_runtime.model import load_onnx


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", required=True, help="exported ONNX file (vloc-export writes one)")
    parser.add_argument("--task", default=None, help="also check the file serves this task (siamese, detect, segment)")
    parser.add_argument("--json", action="store_true", help="print the metadata as JSON instead of a table")


def run(args: argparse.Namespace) -> int:
    model = load_onnx(args.model, args.task)
    inputs = [{"name": i.name, "shape": i.shape, "type": i.type} for i in model.session.get_inputs()]
    outputs = [{"name": o.name, "shape": o.shape, "type": o.type} for o in model.session.get_outputs()]
    if args.json:
        print(json.dumps({"path": str(model.path), "metadata": model.metadata, "inputs": inputs, "outputs": outputs}, indent=2))
        return 0
    print(f"{model.path}: vloc {model.task} model, format version {model.metadata['vloc_format_version']}")
    width = max(len(key) for key in model.raw_metadata)
    for key in sorted(model.raw_metadata):
        print(f"  {key:<{width}}  {model.raw_metadata[key]}")
    for kind, entries in (("input", inputs), ("output", outputs)):
        for entry in entries:
            print(f"  {kind} {entry['name']}: {entry['type']} {entry['shape']}")
    return 0
