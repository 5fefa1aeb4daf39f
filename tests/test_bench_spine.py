"""vloc-bench's measurements: cost figures against hand counts, timings that add up."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from spine_fixtures import TinyModule, TinyNet
from spine_run import inprocess

from vloc_train.run.benchmark import bench_module, markdown_table
from vloc_train.run.cost import fp32_size_mb, parameter_count


def test_bench_module_on_the_tiny_network() -> None:
    torch.manual_seed(0)
    row = bench_module(TinyModule(), "tiny", (32, 32), warmup=1, repeats=3, threads=1, opset=17)
    net = TinyNet(8)
    assert row["params"] == parameter_count(net)
    assert row["imgsz"] == [32, 32]
    # 32x32 input: conv 3->8 /2 -> 16x16, conv 8->8 /2 -> 8x8, linear 8->1; FLOPs = 2 x multiply-adds.
    macs = 16 * 16 * 8 * 3 * 9 + 8 * 8 * 8 * 8 * 9 + 8
    assert row["gflops"] == pytest.approx(2 * macs / 1e9, rel=1e-2)
    # BatchNorm fused away: fewer parameters, and the fp32 size is 4 bytes per remaining value.
    assert row["params_fused"] < row["params"]
    assert row["size_mb"] == pytest.approx(row["params_fused"] * 4 / 1e6, rel=1e-6)
    for backend in ("torch", "onnxruntime"):
        timing = row[backend]
        assert min(timing["latency_ms_pre"], timing["latency_ms_infer"], timing["latency_ms_post"]) > 0
        total = timing["latency_ms_pre"] + timing["latency_ms_infer"] + timing["latency_ms_post"]
        assert timing["fps"] == pytest.approx(1000 / total, rel=1e-2)
    table = markdown_table([row, row], threads=1)
    assert table.count("| tiny | 32x32 |") == 4 and "1.00x" in table


def test_fp32_size_counts_float_buffers() -> None:
    bn = torch.nn.BatchNorm2d(10)
    # weight, bias, running_mean, running_var (num_batches_tracked is an integer, not counted).
    assert fp32_size_mb(bn) == pytest.approx(40 * 4 / 1e6)


@pytest.mark.slow
def test_vloc_bench_siamese_yolov5_matches_the_reference_parameter_count(tmp_path: Path) -> None:
    from vloc_train.cli import bench as bench_cli

    code, out, err = inprocess(bench_cli.main, ["model=siamese_yolov5", "bench.repeats=2", "bench.warmup=1", f"bench.out={tmp_path}"], tmp_path)
    assert code == 0, err[-3000:]
    row = json.loads((tmp_path / "bench.json").read_text())["rows"][0]
    # REFERENCE.md: YOLOv5s backbone 4,171,456 parameters; head Linear(512, 1000) adds 513,000.
    assert row["params"] == 4_171_456 + 513_000
    assert 17.0 < row["size_mb"] < 19.5  # the paper's "18 MB"
    assert "| siamese_yolov5 | 224x224 |" in (tmp_path / "bench.md").read_text()
