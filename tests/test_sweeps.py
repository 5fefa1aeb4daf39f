"""Sweeps that run: an Optuna search (resumed from its SQLite file), a joblib sweep and a submitit sweep.

Each launches real trials: the Optuna search one ``debug=fdr`` step of the quickstart Siamese
model per trial (the search space is the model's), the joblib and submitit sweeps one epoch of
the tiny spine module per job. The search space's own test checks it holds the defaults.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.core.override_parser.types import ChoiceSweep, IntervalSweep
from spine_run import TINY, cli

from vloc_train.run.spine import CONFIG_DIR

REPO = CONFIG_DIR.parent
SEARCH = CONFIG_DIR / "hparams_search" / "siamese_optuna.yaml"


def _search_space() -> dict[str, IntervalSweep | ChoiceSweep]:
    params = yaml.safe_load(SEARCH.read_text())["hydra"]["sweeper"]["params"]
    parsed = OverridesParser.create().parse_overrides([f"{key}={value}" for key, value in params.items()])
    return {override.key_or_group: override.value() for override in parsed}


def _contains(space: IntervalSweep | ChoiceSweep, value: float) -> bool:
    if isinstance(space, IntervalSweep):
        return float(space.start) <= float(value) <= float(space.end)
    return any(float(option) == float(value) for option in space.list)


@pytest.mark.parametrize("experiment", ["quickstart", "siamese_yolov5_cpu", "siamese_yolov5"])
def test_the_search_space_holds_the_defaults(experiment: str, tmp_path: Path) -> None:
    GlobalHydra.instance().clear()
    with initialize_config_dir(version_base="1.3", config_dir=str(CONFIG_DIR)):
        cfg = compose("train", overrides=[f"experiment={experiment}", f"paths.root_dir={tmp_path}", f"paths.output_dir={tmp_path}"])
    GlobalHydra.instance().clear()
    for key, space in _search_space().items():
        value = cfg
        for part in key.split("."):
            value = value[part]
        assert _contains(space, value), f"{experiment}: {key}={value} is outside the search space {space}"


def _jobs(root: Path) -> list[Path]:
    return sorted(path.parent for path in root.glob("multirun/*/*/*/metrics.json"))


@pytest.mark.slow
def test_optuna_search_runs_real_trials_and_resumes_from_its_sqlite_file(tmp_path: Path) -> None:
    import optuna

    storage = f"sqlite:///{tmp_path / 'search.db'}"
    common = ["-m", "experiment=quickstart", "hparams_search=siamese_optuna", "debug=fdr", "export_onnx=false", "~after_run",
              f"paths.data_dir={REPO / 'datasets'}", f"hydra.sweeper.storage={storage}", "hydra.sweeper.sampler.n_startup_trials=2"]  # fmt: skip
    first = cli("vloc-train", *common, "hydra.sweeper.n_trials=2", cwd=tmp_path, timeout=900)
    assert first.returncode == 0, first.stdout[-2000:] + first.stderr[-3000:]
    # A second launch (after a kill, or to search further) loads the study from the file and adds to it.
    second = cli("vloc-train", *common, "hydra.sweeper.n_trials=1", cwd=tmp_path, timeout=900)
    assert second.returncode == 0, second.stdout[-2000:] + second.stderr[-3000:]

    study = optuna.load_study(study_name="quickstart_debug_fdr_search", storage=storage)
    complete = [trial for trial in study.trials if trial.state == optuna.trial.TrialState.COMPLETE]
    assert len(complete) == 3
    space = _search_space()
    for trial in complete:
        assert set(trial.params) == set(space)
        assert all(_contains(space[key], value) for key, value in trial.params.items()), trial.params
    # Each trial's value is the val/auc_roc its own run wrote.
    jobs = _jobs(tmp_path)
    assert len(jobs) == 3
    written = sorted(json.loads((job / "metrics.json").read_text())["val/auc_roc"] for job in jobs)
    assert sorted(trial.value for trial in complete) == pytest.approx(written, abs=1e-12)
    for job in jobs:  # the trial's sampled values reached the run's config
        overrides = yaml.safe_load((job / ".hydra" / "overrides.yaml").read_text())
        resolved = yaml.safe_load((job / ".hydra" / "resolved.yaml").read_text())
        margin = next(item for item in overrides if item.startswith("model.margin="))
        assert float(margin.split("=")[1]) == resolved["model"]["margin"]
    results = sorted(tmp_path.glob("multirun/*/*/optimization_results.yaml"))
    assert len(results) == 2
    assert yaml.safe_load(results[-1].read_text())["best_value"] == pytest.approx(max(written))


@pytest.mark.slow
def test_joblib_sweep_runs_two_jobs_in_worker_processes(tmp_path: Path) -> None:
    result = cli("vloc-train", "-m", "hydra=joblib", *TINY, "trainer.max_epochs=1", "seed=1,2", cwd=tmp_path, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    jobs = _jobs(tmp_path)
    assert [job.name for job in jobs] == ["0", "1"]
    metrics = [json.loads((job / "metrics.json").read_text()) for job in jobs]
    assert [run["seed"] for run in metrics] == [1, 2]
    assert metrics[0]["config_hash"] != metrics[1]["config_hash"]
    assert metrics[0]["config_hash_without_seed"] == metrics[1]["config_hash_without_seed"]
    launcher = yaml.safe_load((jobs[0] / ".hydra" / "hydra.yaml").read_text())["hydra"]["launcher"]
    assert "JoblibLauncher" in launcher["_target_"] and launcher["n_jobs"] == 2
    assert "Joblib" in result.stdout + result.stderr  # Hydra's "Joblib.Parallel(n_jobs=2,...) is launching 2 jobs"


@pytest.mark.slow
def test_submitit_local_sweep_runs_each_job_as_a_submitit_job(tmp_path: Path) -> None:
    result = cli("vloc-train", "-m", "hydra/launcher=submitit_local", "hydra.launcher.timeout_min=10", *TINY, "trainer.max_epochs=1",
                 "seed=1,2", cwd=tmp_path, timeout=900)  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    jobs = _jobs(tmp_path)
    assert [job.name for job in jobs] == ["0", "1"]
    assert [json.loads((job / "metrics.json").read_text())["seed"] for job in jobs] == [1, 2]
    # submitit kept each job's pickled call and its stdout/stderr logs in the sweep's .submitit folder.
    submitted = sorted(jobs[0].parent.glob(".submitit/*/*_result.pkl"))
    assert len(submitted) == 2, sorted(jobs[0].parent.glob(".submitit/**/*"))
    logs = sorted(jobs[0].parent.glob(".submitit/*/*_log.err"))
    assert len(logs) == 2


def _compose_sweep_primary(overrides: list[str]) -> None:
    """Hydra's own check of a sweep's overrides against the primary config (before any job composes)."""
    from hydra.types import RunMode

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        loader = GlobalHydra.instance().config_loader()
        loader.load_configuration(config_name="train", overrides=overrides, run_mode=RunMode.MULTIRUN)


def test_a_sweep_over_experiments_takes_plain_overrides_of_the_groups_they_choose() -> None:
    from hydra.errors import ConfigCompositionException

    from vloc_train.run.spine import sweep_overrides

    argv = ["-m", "experiment=yolov8n_cpu,lightv8n_cpu", "data.num_workers=0", "trainer.max_epochs=1", "seed=1,2"]
    with pytest.raises(ConfigCompositionException, match="data.num_workers"):
        _compose_sweep_primary(argv[1:])  # what Hydra does with the override as typed
    rewritten = sweep_overrides(argv)
    assert rewritten == ["-m", "experiment=yolov8n_cpu,lightv8n_cpu", "++data.num_workers=0", "trainer.max_epochs=1", "seed=1,2"]
    _compose_sweep_primary(rewritten[1:])
    # A single run, or a sweep that does not swap experiments, is passed through untouched.
    assert sweep_overrides(["experiment=yolov8n_cpu", "data.num_workers=0"]) == ["experiment=yolov8n_cpu", "data.num_workers=0"]
    assert sweep_overrides(["-m", "experiment=yolov8n_cpu", "seed=1,2", "data.num_workers=0"])[3] == "data.num_workers=0"
