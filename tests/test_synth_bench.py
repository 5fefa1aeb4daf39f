"""The generation benchmark script runs and writes the JSON it documents."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "bench_generate.py"


def test_bench_generate_writes_json(tmp_path):
    spec = importlib.util.spec_from_file_location("bench_generate", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out = tmp_path / "bench.json"
    assert module.main(["--images", "3", "--width", "160", "--height", "120", "--extent-m", "40",
                        "--resolution-m", "0.05", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["images"] == 3 and result["image_size"] == [160, 120]
    assert result["images_per_second"] > 0 and result["cpu_ms_per_image"] > 0
    assert set(result["ms_per_image"]) == {"render", "condition", "labels", "queue_png"}
    assert result["target_images_per_second"] == 20.0
