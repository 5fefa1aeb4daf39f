"""scripts/bench_lightv8n.py: the per-layer profile and the latency-ratio JSON (structure and consistency, tiny inputs)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
import bench_lightv8n  # noqa: E402


# Each exports the networks and runs onnxruntime: end-to-end runs of the script (tens of seconds).
@pytest.mark.slow
def test_ratio_writes_both_models_with_the_goal_figures(tmp_path):
    out = tmp_path / "ratio.json"
    assert bench_lightv8n.main(["ratio", "--sizes", "64", "--rounds", "3", "--warmup", "1", "--threads", "1", "--out", str(out)]) == 0
    run = json.loads(out.read_text())["runs"][-1]
    assert run["mode"] == "ratio" and run["threads"] == 1 and len(run["load_average_1_5_15min_before"]) == 3
    rows = {row["model"]: row for row in run["results"]}
    assert set(rows) == {"yolov8n", "lightv8n", "lightv8n_single_ghost"}
    assert rows["yolov8n"]["ratio_of_medians"] == 1.0 and rows["yolov8n"]["gflops_ratio"] == 1.0
    light = rows["lightv8n"]
    assert light["params_ratio"] == pytest.approx(0.27, abs=0.01)  # REFERENCE.md: params -72 % (ours -73 %)
    assert light["gflops_ratio"] == pytest.approx(light["gflops"] / rows["yolov8n"]["gflops"], abs=1e-3)
    assert 0.5 < light["gflops_ratio"] < 0.7
    assert light["ort_ms_median"] > 0 and light["ratio_of_medians"] > 0
    # one GhostConv per head branch: fewer FLOPs and parameters than the paper's two
    single = rows["lightv8n_single_ghost"]
    assert single["gflops_ratio"] < light["gflops_ratio"] and single["params_ratio"] < light["params_ratio"]
    # a second run appends, so repeats keep their load averages side by side
    bench_lightv8n.main(["ratio", "--sizes", "64", "--rounds", "2", "--warmup", "0", "--threads", "1", "--out", str(out)])
    assert len(json.loads(out.read_text())["runs"]) == 2


@pytest.mark.slow
def test_layers_accounts_for_every_flop_and_node(tmp_path):
    out = tmp_path / "layers.json"
    bench_lightv8n.main(["layers", "--sizes", "64", "--runs", "2", "--warmup", "1", "--threads", "1",
                         "--models", "lightv8n", "--out", str(out)])  # fmt: skip
    result = json.loads(out.read_text())["runs"][-1]["results"][0]
    groups = {row["name"]: row for row in result["groups"]}
    assert {"layer0", "layer6", "layer9", "layer12", "layer15", "head box s8", "head class s16", "decode"} <= set(groups)
    assert not {"layer7", "layer8", "layer19", "layer21"} & set(groups)  # TrimYOLO removes them
    assert sum(row["gflops"] for row in result["groups"]) == pytest.approx(result["gflops"], abs=1e-3)  # rounded rows
    assert sum(row["share"] for row in result["groups"]) == pytest.approx(1.0, abs=1e-3)
    assert sum(row["ms"] for row in result["kinds"]) == pytest.approx(result["node_ms_sum"], abs=0.01)
    kinds = {row["name"] for row in result["kinds"]}
    assert {"conv 3x3", "conv 1x1", "conv depthwise 5x5", "activation (SiLU)"} <= kinds
    assert groups["head box s8"]["ms"] > 0  # onnxruntime's node names were mapped back to the head


def test_sizes_must_tile_the_network(tmp_path):
    with pytest.raises(SystemExit):
        bench_lightv8n.main(["ratio", "--sizes", "100", "--out", str(tmp_path / "x.json")])
