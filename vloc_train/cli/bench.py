"""``vloc-bench model=NAME`` or ``bench.models=[a,b] bench.imgsz=[320,640]``: what a model costs.

Builds each untrained model from configs/model/<name>.yaml and reports params, fp32 size
(MB), GFLOPs (BatchNorm fused), and latency of the runtime pipeline's pre-processing, of
inference in PyTorch and in onnxruntime, and of post-processing, with FPS =
1000 / (pre + infer + post). Writes bench.json and bench.md (a Markdown table).
"""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path
from typing import Any

import hydra
from hydra import compose
from omegaconf import DictConfig
from vloc_runtime.formats import atomic_write_text
from vloc_runtime.progress import progress
from vloc_runtime.subcommands import CommandError

from vloc_train.run import errors, provenance, spine
from vloc_train.run.benchmark import bench_module, markdown_table

log = logging.getLogger("vloc_train.bench")


def model_names(cfg: DictConfig) -> list[str]:
    names = [str(name) for name in spine.as_list(cfg.bench.models)]
    if not names:
        from hydra.core.hydra_config import HydraConfig

        chosen = HydraConfig.get().runtime.choices.get("model")
        names = [chosen] if chosen and chosen != "None" else []
    if not names:
        raise CommandError("no model to bench; pass model=NAME or bench.models=[a,b] (configs/model/)")
    available = sorted(path.stem for path in (spine.CONFIG_DIR / "model").glob("*.yaml"))
    for name in names:
        if name not in available:
            raise CommandError(f"unknown model {name!r}; choose from {', '.join(available)}")
    return names


def bench(cfg: DictConfig) -> list[dict[str, Any]]:
    sizes = [None] if cfg.bench.imgsz is None else [(int(s), int(s)) for s in spine.as_list(cfg.bench.imgsz)]
    jobs = [(name, size) for name in model_names(cfg) for size in sizes]
    rows = []
    for name, size in progress(jobs, "benchmarking", minimum=1):
        module = spine.build_module(compose(config_name="bench", overrides=[f"model={name}"]))
        module.prepare_untrained_export()
        rows.append(bench_module(module, name, size, int(cfg.bench.warmup), int(cfg.bench.repeats), int(cfg.bench.threads),
                                 int(cfg.bench.opset), int(cfg.bench.batch_size)))  # fmt: skip
        log.info("%s", rows[-1])
    out = Path(cfg.bench.out) if cfg.bench.out else Path(cfg.paths.output_dir)
    report = {"git_sha": provenance.git_sha(), "threads": int(cfg.bench.threads), "rows": rows}
    atomic_write_text(out / "bench.json", json.dumps(report, indent=2) + "\n")
    table = markdown_table(rows, int(cfg.bench.threads))
    atomic_write_text(out / "bench.md", table)
    print(table)
    print(f"bench.json and bench.md in {out}")
    return rows


@hydra.main(version_base="1.3", config_path=str(spine.CONFIG_DIR), config_name="bench")
def hydra_main(cfg: DictConfig) -> None:
    with errors.user_errors("vloc-bench"):
        bench(cfg)


def main(argv: list[str] | None = None) -> int:
    argv = spine.hydra_argv(argv)
    sys.argv = [sys.argv[0], *argv]
    return errors.run_cli("vloc-bench", hydra_main, argv, spine.CONFIG_DIR, ("model",))


if __name__ == "__main__":
    sys.exit(main())
