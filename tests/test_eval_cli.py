"""``vloc-eval`` on the Siamese family: which data it reads, which threshold the test stage uses.

The checkpoint is an untrained Siamese YOLOv5 (16-d embedding, 32 px) written in Lightning's
checkpoint layout with the vloc keys, so these tests need no training; its stored threshold is a
sentinel no validation would choose, which tells the training threshold apart from a fresh one.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from siamese_data import SENTINEL_THRESHOLD, make_pairs_dataset, write_untrained_checkpoint
from spine_run import inprocess

from vloc_train.cli import eval as eval_cli
from vloc_train.data.pairs_datamodule import PairDataModule


@pytest.fixture(scope="module")
def pairs_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("eval_pairs") / "pairs"
    return make_pairs_dataset(root, places=6, pairs_per_split={"train": 12, "val": 24, "test": 24}, image_size=40)


def test_missing_named_data_dir_is_an_error_not_a_generated_set(tmp_path: Path) -> None:
    checkpoint = write_untrained_checkpoint(tmp_path / "untrained.ckpt")
    missing = tmp_path / "no_such_dataset"
    code, out, err = inprocess(eval_cli.main, [f"ckpt_path={checkpoint}", "data=pairs", f"data.data_dir={missing}",
                                               "data.image_size=32", f"out={tmp_path / 'eval'}"], tmp_path)  # fmt: skip
    assert code != 0, out[-2000:]
    assert not missing.exists(), "vloc-eval rendered the synthetic set into a folder the user named"
    errors = [line for line in err.splitlines() if line.strip()]
    assert len(errors) == 1 and errors[0].startswith("vloc-eval: error:") and str(missing) in errors[0], err
    assert not (tmp_path / "eval" / "metrics.json").exists()


def test_a_named_folder_without_pairs_is_never_rendered_into(tmp_path: Path) -> None:
    folder = tmp_path / "my_images"
    folder.mkdir()
    (folder / "note.txt").write_text("mine\n")
    module = PairDataModule(data_dir=str(folder), generated_dir=str(tmp_path / "pairs_small"), generate_if_missing=True)
    with pytest.raises(Exception, match="pairs CSV|train.csv"):
        module.prepare_data()
        module.setup()
    assert sorted(p.name for p in folder.iterdir()) == ["note.txt"]


def test_the_synthetic_default_folder_is_still_generated(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    rendered: list[tuple[str, Path, str]] = []

    def fake_generate(preset: str, out: Path, seed: int = 0, size: str = "small") -> Path:
        rendered.append((preset, Path(out), size))
        return Path(out)

    import vloc_train.data.synth as synth

    monkeypatch.setattr(synth, "generate", fake_generate)
    default = tmp_path / "datasets" / "pairs_small"
    PairDataModule(data_dir=str(default), generated_dir=str(default), generate_if_missing=True).prepare_data()
    assert rendered == [("pairs", default, "small")]
    # The same folder spelt differently (relative to the working directory) is still the default.
    monkeypatch.chdir(tmp_path)
    PairDataModule(data_dir="datasets/pairs_small", generated_dir=str(default), generate_if_missing=True).prepare_data()
    assert len(rendered) == 2


def test_configs_generate_only_their_own_synthetic_folder() -> None:
    """pairs.yaml renders into the folder its preset and size name; an experiment's data_dir matches it."""
    from hydra import compose, initialize_config_dir

    from vloc_train.run.spine import CONFIG_DIR

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        for experiment in ("quickstart", "siamese_yolov5_cpu", "siamese_yolov5"):
            cfg = compose("train", overrides=[f"experiment={experiment}", "paths.root_dir=/r"], return_hydra_config=False)
            assert cfg.data.generated_dir == cfg.data.data_dir, experiment
        cfg = compose("train", overrides=["experiment=quickstart", "paths.root_dir=/r", "data.data_dir=/elsewhere"])
        assert cfg.data.generated_dir == "/r/datasets/pairs_easy_small" != cfg.data.data_dir


def test_test_stage_uses_the_threshold_chosen_on_validation(tmp_path: Path, pairs_dir: Path) -> None:
    checkpoint = write_untrained_checkpoint(tmp_path / "untrained.ckpt", pairs_dir)
    code, out, err = inprocess(eval_cli.main, [f"ckpt_path={checkpoint}", f"out={tmp_path / 'eval'}"], tmp_path)
    assert code == 0, out[-3000:] + err[-3000:]
    metrics = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert metrics["val/threshold"] != pytest.approx(SENTINEL_THRESHOLD)
    assert metrics["test/threshold"] == pytest.approx(metrics["val/threshold"])


def test_test_only_uses_the_checkpoint_threshold(tmp_path: Path, pairs_dir: Path) -> None:
    checkpoint = write_untrained_checkpoint(tmp_path / "untrained.ckpt", pairs_dir)
    code, out, err = inprocess(eval_cli.main, [f"ckpt_path={checkpoint}", "stages=[test]", f"out={tmp_path / 'eval'}"], tmp_path)
    assert code == 0, out[-3000:] + err[-3000:]
    metrics = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert metrics["test/threshold"] == pytest.approx(SENTINEL_THRESHOLD)


# ---------------------------------------------------------------- what the docs and configs say

REPO = Path(__file__).resolve().parents[1]


def shared_data() -> Path:
    import os

    root = os.environ.get("VLOC_SHARED_DATA")
    return Path(root) if root else REPO.parent / "shared" / "data"


NORDLAND = shared_data() / "nordland_tiny_64x32"
needs_nordland = pytest.mark.skipif(not (NORDLAND / "summer").is_dir(), reason="shared Nordland set absent")


def cited_commands(path: Path) -> list[list[str]]:
    """The shell commands a config file's comments cite (``#   vloc-... `` / ``#   python scripts/...``)."""
    import shlex

    commands = []
    for line in path.read_text().splitlines():
        text = line.lstrip("#").strip()
        if line.startswith("#") and text.startswith(("vloc-", "python scripts/")):
            commands.append(shlex.split(text))
    return commands


@pytest.fixture(scope="module")
def nordland_pairs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The Nordland pairs made by the very command configs/data/pairs_nordland.yaml cites."""
    from vloc_train.cli import data as data_cli

    (command,) = cited_commands(REPO / "configs" / "data" / "pairs_nordland.yaml")
    assert command[:3] == ["vloc-data", "convert", "nordland"], f"pairs_nordland.yaml cites {' '.join(command)}"
    out = tmp_path_factory.mktemp("nordland") / "nordland_pairs"
    arguments = [str(NORDLAND) if arg.endswith("nordland_tiny_64x32") else str(out) if arg == "datasets/nordland_pairs" else arg
                 for arg in command[1:]]  # fmt: skip
    assert str(out) in arguments and str(NORDLAND) in arguments
    assert data_cli.main(arguments) == 0
    return out


@needs_nordland
def test_the_nordland_config_cites_a_command_that_makes_its_layout(nordland_pairs: Path) -> None:
    for name in ("train.csv", "val.csv", "test.csv"):
        assert (nordland_pairs / name).is_file(), name


@needs_nordland
def test_the_documented_raw_pixel_nordland_figure_is_on_the_pairs_it_names(nordland_pairs: Path) -> None:
    """docs/siamese.md's raw-pixel floor is computed on the test pairs the network was scored on."""
    import re

    import cv2
    import numpy as np

    from vloc_train.data.formats.pairs import read_pairs_csv
    from vloc_train.eval.baselines import RawPixels, pair_distances
    from vloc_train.metrics.pairs import auc_roc

    text = (REPO / "docs" / "siamese.md").read_text()
    match = re.search(r"32x16 grey raw-pixel thumbnails gets test ROC AUC \*\*([0-9.]+)\*\* on the\s+same (\d+) test pairs", text)
    assert match, "docs/siamese.md: the raw-pixel Nordland sentence does not say on how many test pairs it was measured"
    figure, count = float(match.group(1)), int(match.group(2))
    # The network's figure: siamese_nordland_cpu caps every split at data.max_pairs pairs.
    from omegaconf import OmegaConf

    assert count == OmegaConf.load(REPO / "configs" / "experiment" / "siamese_nordland_cpu.yaml").data.max_pairs
    records = read_pairs_csv(nordland_pairs / "test.csv")[:count]
    baseline = RawPixels((16, 32))
    descriptions = {p: baseline.describe(cv2.imread(str(p))) for r in records for p in (r.image_a, r.image_b)}
    distances = pair_distances(baseline, descriptions, [(r.image_a, r.image_b) for r in records])
    assert auc_roc(np.array([r.label for r in records]), distances) == pytest.approx(figure, abs=6e-4)


def test_the_documented_loop_demo_is_the_one_the_quickstart_runs() -> None:
    """docs/siamese.md names the quickstart's trajectory and its real frame counts."""
    from omegaconf import OmegaConf

    from vloc_train.data.synth.presets import flight
    from vloc_train.data.synth.trajectories import scene

    demo = OmegaConf.load(REPO / "configs" / "experiment" / "quickstart.yaml").after_run
    # loop_demo's defaults: the localization pass queried against the learning pass.
    assert demo.get("flight_pass", "localization") == "localization" and demo.get("database_pass", "learning") == "learning"
    extent = flight.preset_world(int(demo.seed)).extent_m
    fx, fy = flight.ANCHORS[demo.trajectory]
    counts = {name: len(scene(demo.trajectory, (fx * extent, fy * extent), spacing, start_m=0.0 if name == "learning" else spacing / 2).distances_m)
              for name, (spacing, _, _) in flight.PASSES.items()}  # fmt: skip
    text = " ".join((REPO / "docs" / "siamese.md").read_text().split())
    assert f"trajectory `{demo.trajectory}`" in text
    assert f"its {counts['localization']} localization frames against the {counts['learning']} learning frames" in text, counts


# ---------------------------------------------------------------- files: one pairs CSV, query/reference folders


def _raw_pixel_description(path: Path, size: tuple[int, int] = (24, 32)):
    """Independent of vloc_train.eval.baselines: grey, area-resized, standardised."""
    import cv2
    import numpy as np

    grey = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2GRAY)
    thumb = cv2.resize(grey, (size[1], size[0]), interpolation=cv2.INTER_AREA).astype(np.float64).ravel()
    return (thumb - thumb.mean()) / thumb.std()


def test_a_single_pairs_csv_is_scored_with_the_baselines_beside(tmp_path: Path, pairs_dir: Path) -> None:
    import csv

    import numpy as np

    from vloc_train.metrics.pairs import auc_roc, evaluate_pairs

    checkpoint = write_untrained_checkpoint(tmp_path / "untrained.ckpt")  # records no data config: none is needed
    out = tmp_path / "eval"
    code, stdout, err = inprocess(eval_cli.main, [f"ckpt_path={checkpoint}", f"pairs={pairs_dir / 'test.csv'}", f"out={out}",
                                                  "files.baselines=[raw_pixels,hog,orb_ransac]"], tmp_path)  # fmt: skip
    assert code == 0, stdout[-3000:] + err[-3000:]
    metrics = json.loads((out / "metrics.json").read_text())
    rows = list(csv.DictReader((out / "plots" / "pairs_scores.csv").open()))
    labels = np.array([int(r["label"]) for r in rows])
    distances = np.array([float(r["distance"]) for r in rows])
    assert len(rows) == 24 and metrics["pairs/count"] == 24
    # At the checkpoint's own threshold (no threshold is chosen on the evaluated pairs).
    own = evaluate_pairs(labels, distances, SENTINEL_THRESHOLD).metrics
    assert metrics["pairs/threshold"] == SENTINEL_THRESHOLD and metrics["pairs/accuracy"] == pytest.approx(own["accuracy"])
    assert metrics["pairs_best/auc_roc"] == pytest.approx(auc_roc(labels, distances), abs=1e-5)
    # The raw-pixel floor, recomputed here from its definition.
    described = {p: _raw_pixel_description(Path(p)) for r in rows for p in (r["image_a"], r["image_b"])}
    raw = np.array([np.sqrt(((described[r["image_a"]] - described[r["image_b"]]) ** 2).mean()) for r in rows])
    assert metrics["baselines"]["raw_pixels"]["pairs_best/auc_roc"] == pytest.approx(auc_roc(labels, raw), abs=1e-9)
    for name in ("raw_pixels", "hog", "orb_ransac"):
        assert f"| {name} |" in stdout and 0.0 <= metrics["baselines"][name]["pairs_best/auc_roc"] <= 1.0
        assert "retrieval/recall_at_1" in metrics["baselines"][name]  # 12 x 12 matchings: ORB retrieval runs too
    assert (out / "table.md").read_text() == metrics["table"]
    for name in ("pairs_pr", "pairs_distance_histogram", "retrieval_pr", "worst_mistakes"):
        assert (out / "plots" / f"{name}.png").read_bytes()[:4] == b"\x89PNG", name


@pytest.fixture(scope="module")
def place_folders(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, list[tuple[str, str]]]:
    """query/ and ref/: two views of each of 8 places (their own file names); the true matches by name."""
    import cv2
    import numpy as np

    root = tmp_path_factory.mktemp("places")
    views = make_pairs_dataset(root / "views", places=8, pairs_per_split={"all": 16}, image_size=40, seed=4)
    rows = [line.split(",") for line in (views / "all.csv").read_text().splitlines()[1:]]
    (root / "query").mkdir()
    (root / "ref").mkdir()
    truth = []
    for index, (a, b, label) in enumerate(rows):
        if label == "1":
            query, reference = f"q{index:02d}.png", f"r{index:02d}.png"
            cv2.imwrite(str(root / "query" / query), cv2.imread(str(views / a)))
            cv2.imwrite(str(root / "ref" / reference), cv2.imread(str(views / b)))
            truth.append((query, reference))
    # A reference with no query (a distractor) keeps the indices of the two folders apart.
    cv2.imwrite(str(root / "ref" / "r00_distractor.png"), np.random.default_rng(9).integers(0, 256, (40, 40, 3), dtype=np.uint8))
    return root / "query", root / "ref", truth


def _folder_eval(tmp_path: Path, queries: Path, references: Path, ground_truth: Path, name: str) -> tuple[int, str, dict]:
    checkpoint = write_untrained_checkpoint(tmp_path / "untrained.ckpt")
    out = tmp_path / name
    code, stdout, err = inprocess(eval_cli.main, [f"ckpt_path={checkpoint}", f"queries={queries}", f"references={references}",
                                                  f"ground_truth={ground_truth}", f"out={out}"], tmp_path)  # fmt: skip
    metrics = json.loads((out / "metrics.json").read_text()) if (out / "metrics.json").is_file() else {}
    return code, stdout + err, metrics


def test_query_reference_folders_with_a_csv_or_vpr_bench_ground_truth(tmp_path: Path, place_folders) -> None:
    import numpy as np

    queries, references, truth = place_folders
    query_names = sorted(p.name for p in queries.iterdir())
    reference_names = sorted(p.name for p in references.iterdir())
    gt_csv = tmp_path / "gt.csv"
    gt_csv.write_text("query,reference\n" + "".join(f"{q},{r}\n" for q, r in truth))
    vpr = np.empty((len(query_names), 2), dtype=object)  # VPR-Bench: [query index, [reference indices]]
    for row, (q, r) in enumerate(truth):
        vpr[row] = [query_names.index(q), [reference_names.index(r)]]
    np.save(tmp_path / "ground_truth_new.npy", vpr, allow_pickle=True)
    pairs = np.array([[query_names.index(q), reference_names.index(r)] for q, r in truth], dtype=np.int64)
    np.save(tmp_path / "gt_pairs.npy", pairs)
    results = {}
    for name, file in (("csv", gt_csv), ("vpr", tmp_path / "ground_truth_new.npy"), ("int", tmp_path / "gt_pairs.npy")):
        code, output, metrics = _folder_eval(tmp_path, queries, references, file, name)
        assert code == 0, output[-3000:]
        results[name] = metrics
        assert not any(key.startswith("pairs") for key in metrics)
    keys = [key for key in results["csv"] if key.startswith("retrieval/") and key != "retrieval/source"]
    assert "retrieval/recall_at_10" in keys and "retrieval/auc_pr" in keys
    for key in keys:
        assert results["vpr"][key] == results["csv"][key] == results["int"][key], key
    # Raw pixels recomputed from their definition: Recall@1 over the folders.
    described_q = np.stack([_raw_pixel_description(queries / n) for n in query_names])
    described_r = np.stack([_raw_pixel_description(references / n) for n in reference_names])
    distances = np.sqrt(((described_q[:, None] - described_r[None]) ** 2).mean(axis=2))
    truth_index = {query_names.index(q): reference_names.index(r) for q, r in truth}
    expected = np.mean([np.argmin(distances[q]) == truth_index[q] for q in range(len(query_names))])
    assert results["csv"]["baselines"]["raw_pixels"]["retrieval/recall_at_1"] == pytest.approx(expected)
    # The network's Recall@1 is what its best-matches file says.
    import csv

    best = list(csv.DictReader((tmp_path / "csv" / "plots" / "retrieval_best_matches.csv").open()))
    assert results["csv"]["retrieval/recall_at_1"] == pytest.approx(np.mean([int(r["correct"]) for r in best]))


def test_bad_ground_truth_is_refused_in_one_line(tmp_path: Path, place_folders) -> None:
    queries, references, truth = place_folders
    bad = tmp_path / "gt.csv"
    bad.write_text("query,reference\n" + f"{truth[0][0]},no_such.png\n")
    code, output, _ = _folder_eval(tmp_path, queries, references, bad, "bad")
    lines = [line for line in output.splitlines() if line.startswith("vloc-eval: error:")]
    assert code == 2 and len(lines) == 1 and "no_such.png" in lines[0] and f"{bad}:2" in lines[0], output[-2000:]
    checkpoint = write_untrained_checkpoint(tmp_path / "untrained.ckpt")
    code, out, err = inprocess(eval_cli.main, [f"ckpt_path={checkpoint}", f"queries={queries}"], tmp_path)
    assert code == 2 and "references=" in err and "ground_truth=" in err


def test_orb_ransac_counts_inliers_of_a_shifted_view_not_of_another_place() -> None:
    import cv2
    import numpy as np

    from vloc_train.eval.baselines import OrbRansac, build_baselines

    rng = np.random.default_rng(0)
    scene = cv2.GaussianBlur(rng.integers(0, 256, (300, 400), dtype=np.uint8), (0, 0), 1.5)
    other = cv2.GaussianBlur(rng.integers(0, 256, (300, 400), dtype=np.uint8), (0, 0), 1.5)
    orb = OrbRansac()
    view_a, view_b = scene[20:260, 30:350], scene[40:280, 10:330]  # the same place, shifted 20 px
    same = orb.inliers(orb.describe(view_a), orb.describe(view_b))
    different = orb.inliers(orb.describe(view_a), orb.describe(other[20:260, 30:350]))
    assert same >= 50 and different <= 10, (same, different)
    assert orb.distances(orb.describe(view_a), [orb.describe(view_b)])[0] == pytest.approx(1 / (1 + same))
    with pytest.raises(ValueError, match="unknown baseline"):
        build_baselines(["sift"])


def _hog_by_loops(grey, cell: int = 8, block: int = 2, bins: int = 9, clip: float = 0.2):
    """HOG pixel by pixel and block by block (the Dalal-Triggs recipe written out), the reference."""
    import math

    import numpy as np

    height, width = grey.shape
    cells = np.zeros((height // cell, width // cell, bins))
    for y in range((height // cell) * cell):
        for x in range((width // cell) * cell):
            dx = float(grey[y, x + 1]) - float(grey[y, x - 1]) if 0 < x < width - 1 else 0.0
            dy = float(grey[y + 1, x]) - float(grey[y - 1, x]) if 0 < y < height - 1 else 0.0
            angle = math.degrees(math.atan2(dy, dx)) % 180.0
            position = angle / (180.0 / bins) - 0.5
            low = math.floor(position)
            cells[y // cell, x // cell, low % bins] += math.hypot(dx, dy) * (1 - (position - low))
            cells[y // cell, x // cell, (low + 1) % bins] += math.hypot(dx, dy) * (position - low)
    out = []
    for by in range(cells.shape[0] - block + 1):
        for bx in range(cells.shape[1] - block + 1):
            v = cells[by : by + block, bx : bx + block].ravel()
            v = np.minimum(v / math.sqrt((v**2).sum() + 1e-12), clip)
            out.append(v / math.sqrt((v**2).sum() + 1e-12))
    return np.concatenate(out)


def test_hog_matches_the_recipe_written_out() -> None:
    import numpy as np

    from vloc_train.eval.baselines import Hog, hog_descriptor

    rng = np.random.default_rng(3)
    grey = rng.integers(0, 256, (24, 32)).astype(np.uint8)
    np.testing.assert_allclose(hog_descriptor(grey), _hog_by_loops(grey), atol=1e-6)
    # Vertical stripes: every gradient is horizontal (0 degrees), split between the bins centred at 10 and 170.
    stripes = np.zeros((16, 16), np.uint8)
    stripes[:, ::4] = 255
    block = hog_descriptor(stripes)[:36].reshape(4, 9)
    assert np.allclose(block[:, 1:8], 0) and np.allclose(block[:, 0], block[:, 8]) and block[:, 0].min() > 0
    assert Hog((48, 64)).describe(np.zeros((30, 50, 3), np.uint8)).shape == (5 * 7 * 36,)
    with pytest.raises(ValueError, match="multiples of 8"):
        Hog((20, 64))
