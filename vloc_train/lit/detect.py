"""``DetectionModule``: the YOLOv8 family (YOLOv8n/s, GDetect, TrimYOLO, Wise-IoU, Lightv8n) as a VlocModule.

Every variant is a constructor argument (so a Hydra config): ``head`` (detect | gdetect),
``structure`` (full | trim), ``scale`` (n | s), ``box_loss`` (ciou, giou, diou, wiou_v1..3).
``network`` (a Hydra spec, ``{_target_: <constructor>}``, in every model config) names the network;
``architecture`` (default ``yolov8``) names its family, and without ``network`` picks a built-in one:
the seed 002 Table 4 baselines (``yolov3_tiny``, ``yolov5``, ``yolov6``, ``yolov7_tiny``;
:mod:`vloc_train.models.detectors`) are trained, evaluated and exported through the same code;
anchor-based heads use the YOLOv5 loss (gains ``box_gain``, ``obj_gain``, ``cls_gain``), YOLOv6 the
task-aligned one.

Optimisation follows ultralytics / seed 002: SGD (Nesterov) in three parameter groups
(weights with weight decay; BatchNorm weights and all biases without), linear decay from
lr0 to lr0 x lrf over the epochs, and a warmup over ``warmup_epochs`` in which the bias
learning rate falls from ``warmup_bias_lr`` while the others rise from 0 and momentum rises
from ``warmup_momentum``. Unlike ultralytics we step every batch (no accumulation to a
nominal batch of 64) and apply no minimum of 100 warmup iterations, which suits short
CPU runs; the EMA of the weights is the spine's ``callbacks/ema`` (decay 0.9999, ramp
2000 steps in the paper experiments). AMP comes from ``trainer=gpu`` (16-mixed).

The monitor is ``val/map50_95`` (COCO's primary metric, task/detect.yaml). Under DDP every rank
gathers all ranks' per-image boxes before scoring, so the metrics that are logged, monitored and
written are those of the whole split (the datamodule's unpadded sampler gives each image to one rank).
"""

from __future__ import annotations

import copy
import json
import logging
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from vloc_runtime.detection import LetterboxInfo, unletterbox_boxes
from vloc_runtime.semantic_library import METADATA_KEY as SEMANTIC_LIBRARY_KEY
from vloc_runtime.semantic_library import SemanticLibrary, library_mapping
from vloc_runtime.subcommands import CommandError

from vloc_train.data.detection_datamodule import round_image_size
from vloc_train.lit.base import VlocModule
from vloc_train.losses.iou import wiou_momentum
from vloc_train.metrics.detection import (
    DetectionResult,
    ImageBoxes,
    evaluate_detections,
    save_detection_plots,
)
from vloc_train.models.blocks import fuse_model
from vloc_train.models.box_ops import postprocess_predictions
from vloc_train.models.detectors import (
    build_detection_loss,
    build_detector,
    describe_architecture,
    network_spec,
)
from vloc_train.models.yolov8 import DecodedDetector

log = logging.getLogger(__name__)


class DetectionModule(VlocModule):
    task = "detect"
    monitor = "val/map50_95"
    monitor_mode = "max"
    runtime_pipeline = "vloc_runtime.detection:Detector"

    def __init__(
        self,
        num_classes: int = 13,
        class_names: list[str] | None = None,
        scale: str = "n",
        head: str = "detect",
        structure: str = "full",
        trim_heads: str = "12_15",
        reg_max: int = 16,
        imgsz: int = 640,
        box_loss: str = "ciou",
        wiou_alpha: float = 1.9,
        wiou_delta: float = 3.0,
        wiou_momentum: float | None = None,
        box_gain: float = 7.5,
        cls_gain: float = 0.5,
        dfl_gain: float = 1.5,
        lr0: float = 0.01,
        lrf: float = 0.01,
        momentum: float = 0.937,
        weight_decay: float = 5e-4,
        warmup_epochs: float = 3.0,
        warmup_momentum: float = 0.8,
        warmup_bias_lr: float = 0.1,
        gradient_clip_norm: float = 10.0,
        val_conf_threshold: float = 0.001,
        conf_threshold: float = 0.25,
        iou_threshold: float = 0.7,
        max_detections: int = 300,
        soft_nms: bool = False,
        soft_nms_sigma: float = 0.5,
        channels_last: bool = True,
        optimizer: str = "sgd",
        architecture: str = "yolov8",
        obj_gain: float = 1.0,
        semantic_library: Any = None,
        network: dict[str, Any] | None = None,
        compile_training: bool = False,
    ):
        super().__init__()
        # The network's constructor as a plain spec (model configs give one; None: the built-in
        # family ``architecture``), kept in the hyperparameters so a checkpoint rebuilds it.
        network = network_spec(network, architecture)
        # A semantic library (seed 001: the classes that may describe a place) travels in the export's
        # metadata as JSON (key semantic_library); given as a SemanticLibrary, a mapping or None.
        semantic_library = library_mapping(semantic_library)
        self.save_hyperparameters()
        # Same rule as the datamodule: round up to a multiple of the largest stride, with a warning.
        self.hparams.imgsz = round_image_size(imgsz)
        self.model = build_detector(architecture, num_classes, scale, head, structure, reg_max, trim_heads, network)
        self.criterion = build_detection_loss(
            architecture, self.model, num_classes, reg_max, box_loss, box_gain, cls_gain, dfl_gain, obj_gain,
            wiou_alpha=wiou_alpha, wiou_delta=wiou_delta, wiou_momentum=wiou_momentum or 0.01,
        )  # fmt: skip
        if channels_last:
            # NHWC lets oneDNN (CPU) and cuDNN (AMP) pick faster convolution kernels; measured
            # about 1.5x on a training step of YOLOv8n on 2 CPU cores.
            self.model.to(memory_format=torch.channels_last)
        if optimizer not in ("sgd", "adamw"):
            raise CommandError(f"model.optimizer must be 'sgd' or 'adamw', got {optimizer!r}")
        self.class_names = list(class_names) if class_names else [str(i) for i in range(num_classes)]
        if len(self.class_names) != num_classes:
            raise CommandError(f"model.class_names has {len(self.class_names)} names but num_classes is {num_classes}")
        # Per stage: (sample index, ground truth, predictions) of each image this rank evaluated.
        self._eval_images: dict[str, list[tuple[Any, ImageBoxes, ImageBoxes]]] = {}
        self.results: dict[str, DetectionResult] = {}
        self._fill_uninitialized_before: bool | None = None  # torch's setting while a stage runs (setup / teardown)
        # The training forward through torch.compile (inductor): built on the first training step and held
        # outside the module tree, so parameter names, checkpoints, EMA and export see the plain network.
        # Validation, test, predict and export stay eager (no second graph to compile for eval mode).
        self._compiled_training_forward: list[Any] = []

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        return self.model(self.network_input(images))

    def network_input(self, images: torch.Tensor) -> torch.Tensor:
        """The network's input from a batch: uint8 pixels (what the loaders ship) become floats 0-1 here,
        on the training device; float images are taken as already 0-1. Channels-last when the model is."""
        layout = torch.channels_last if self.hparams.channels_last else torch.contiguous_format
        if images.dtype == torch.uint8:
            # The loader's batch is a channels-last view of (B, S, S, 3) pixels: the conversion keeps that layout.
            return images.contiguous(memory_format=layout).to(torch.float32).div_(255.0)
        return images.contiguous(memory_format=layout)

    # ------------------------------------------------------------------ data checks
    def setup(self, stage: str) -> None:
        # Under deterministic algorithms (the trainer presets' deterministic: true) torch also fills every
        # new tensor with NaN, so reading memory an op left unwritten shows; that is a debugging aid, not
        # part of repeatability (same ops, same threads, same bits), and costs ~2,200 fill kernels a YOLOv8n
        # step. The bit-equal repeat test (tests/test_determinism.py) checks runs still repeat without it.
        if self._fill_uninitialized_before is None:
            self._fill_uninitialized_before = torch.utils.deterministic.fill_uninitialized_memory
            torch.utils.deterministic.fill_uninitialized_memory = False
        datamodule = getattr(self.trainer, "datamodule", None) if self._trainer is not None else None
        if datamodule is None or not hasattr(datamodule, "num_classes"):
            return
        datamodule.setup(stage)
        if datamodule.num_classes != self.hparams.num_classes:
            raise CommandError(
                f"dataset {datamodule.hparams.dataset_yaml} has {datamodule.num_classes} classes but model.num_classes is "
                f"{self.hparams.num_classes}; set model.num_classes={datamodule.num_classes}"
            )
        if datamodule.imgsz != self.hparams.imgsz:
            raise CommandError(f"data.imgsz {datamodule.imgsz} differs from model.imgsz {self.hparams.imgsz}; set both (the experiment does)")
        if not self.hparams.class_names:
            # Stored in hparams so checkpoints (and so exports) carry the dataset's names.
            self.class_names = list(datamodule.names)
            self.hparams.class_names = list(datamodule.names)

    def teardown(self, stage: str) -> None:
        if self._fill_uninitialized_before is not None:
            torch.utils.deterministic.fill_uninitialized_memory = self._fill_uninitialized_before
            self._fill_uninitialized_before = None

    # ------------------------------------------------------------------ optimisation
    def configure_optimizers(self):
        decay, no_decay, biases = [], [], []
        for module in self.model.modules():
            for name, parameter in module.named_parameters(recurse=False):
                if not parameter.requires_grad:
                    continue
                if name == "bias":
                    biases.append(parameter)
                elif isinstance(module, nn.BatchNorm2d):
                    no_decay.append(parameter)
                else:
                    decay.append(parameter)
        hp = self.hparams
        groups = [
            {"params": decay, "weight_decay": hp.weight_decay, "group": "weights"},
            {"params": no_decay, "weight_decay": 0.0, "group": "bn"},
            {"params": biases, "weight_decay": 0.0, "group": "bias"},
        ]
        if hp.optimizer == "adamw":
            # momentum plays beta1, as in ultralytics' AdamW choice for short schedules
            return torch.optim.AdamW(groups, lr=hp.lr0, betas=(hp.momentum, 0.999))
        return torch.optim.SGD(groups, lr=hp.lr0, momentum=hp.momentum, nesterov=True)

    def lr_factor(self, epoch: float) -> float:
        """Linear decay from 1 to lrf over max_epochs."""
        epochs = max(self.trainer.max_epochs or 1, 1)
        return (1 - epoch / epochs) * (1.0 - self.hparams.lrf) + self.hparams.lrf

    def on_fit_start(self) -> None:
        if self.hparams.box_loss.startswith("wiou") and self.hparams.wiou_momentum is None:
            batches = int(self.trainer.num_training_batches) if math.isfinite(self.trainer.num_training_batches) else 100
            self.criterion.set_wiou_momentum(wiou_momentum(batches, self.trainer.max_epochs or 1))

    def on_train_epoch_start(self) -> None:
        datamodule = getattr(self.trainer, "datamodule", None)
        if datamodule is not None and hasattr(datamodule, "set_epoch"):
            datamodule.set_epoch(self.current_epoch, self.trainer.max_epochs or 1)

    def on_train_batch_start(self, batch, batch_index: int) -> None:
        hp = self.hparams
        batches = self.trainer.num_training_batches
        batches = int(batches) if math.isfinite(batches) else 1
        step = self.current_epoch * batches + batch_index
        warmup_steps = round(hp.warmup_epochs * batches)
        factor = self.lr_factor(self.current_epoch)
        for optimizer in self.trainer.optimizers:
            for group in optimizer.param_groups:
                target = hp.lr0 * factor
                if step < warmup_steps:
                    start = hp.warmup_bias_lr if group.get("group") == "bias" else 0.0
                    group["lr"] = float(np.interp(step, [0, warmup_steps], [start, target]))
                    momentum = float(np.interp(step, [0, warmup_steps], [hp.warmup_momentum, hp.momentum]))
                else:
                    group["lr"] = target
                    momentum = hp.momentum
                if "betas" in group:
                    group["betas"] = (momentum, group["betas"][1])
                else:
                    group["momentum"] = momentum

    def configure_gradient_clipping(self, optimizer, gradient_clip_val=None, gradient_clip_algorithm=None) -> None:
        clip = gradient_clip_val if gradient_clip_val is not None else self.hparams.gradient_clip_norm
        if clip:
            self.clip_gradients(optimizer, gradient_clip_val=clip, gradient_clip_algorithm=gradient_clip_algorithm or "norm")

    def training_forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        """The network's raw outputs for a training batch: eager, or compiled with ``compile_training``."""
        if not self.hparams.compile_training:
            return self.model(images)
        if not self._compiled_training_forward:
            # dynamic=False: one specialised graph per batch shape (the epoch's last, smaller batch compiles
            # once more in the first epoch).
            log.warning("model.compile_training: the first steps compile the network (minutes on a CPU), and "
                        "compiled training is not bit-reproducible: two runs of one seed differ in the last digits")
            self._compiled_training_forward.append(torch.compile(self.model, dynamic=False))
        return self._compiled_training_forward[0](images)

    def training_step(self, batch, batch_index: int) -> torch.Tensor:
        images, targets, _ = batch
        total, parts = self.criterion(self.training_forward(self.network_input(images)), targets)
        size = images.shape[0]
        self.log("train/loss", total / size, prog_bar=True, on_step=True, on_epoch=True, batch_size=size)
        self.log_dict({f"train/{name}": part for name, part in zip(self.criterion.part_names, parts)}, on_step=False, on_epoch=True, batch_size=size)
        return total

    # ------------------------------------------------------------------ evaluation
    def predict_images(self, images: torch.Tensor, conf_threshold: float | None = None) -> list[torch.Tensor]:
        """Decoded, NMS-ed detections per image in network-input pixels: (K, 6) x1 y1 x2 y2 score class."""
        hp = self.hparams
        decoded = self.model.head.decode(self.model(self.network_input(images)))
        return postprocess_predictions(
            decoded.float(), hp.val_conf_threshold if conf_threshold is None else conf_threshold, hp.iou_threshold,
            hp.max_detections, hp.soft_nms, hp.soft_nms_sigma,
        )  # fmt: skip

    def _eval_step(self, stage: str, batch) -> None:
        images, targets, metas = batch
        raw = self.model(self.network_input(images))
        total, _ = self.criterion(raw, targets)
        self.log(f"{stage}/loss", total / images.shape[0], on_epoch=True, batch_size=images.shape[0], sync_dist=True)
        hp = self.hparams
        detections = postprocess_predictions(self.model.head.decode(raw).float(), hp.val_conf_threshold, hp.iou_threshold, hp.max_detections, hp.soft_nms, hp.soft_nms_sigma)
        records = self._eval_images.setdefault(stage, [])
        for found, meta in zip(detections, metas):
            info = LetterboxInfo(*meta["letterbox"])
            found = found.detach().cpu().numpy().astype(np.float64)
            records.append((meta.get("index", meta["path"]), ImageBoxes(meta["boxes_xyxy"], meta["class_ids"]),
                            ImageBoxes(unletterbox_boxes(found[:, :4], info), found[:, 5].astype(np.int64), found[:, 4])))

    def validation_step(self, batch, batch_index: int) -> None:
        self._eval_step("val", batch)

    def test_step(self, batch, batch_index: int) -> None:
        self._eval_step("test", batch)

    def on_validation_epoch_start(self) -> None:
        self._eval_images["val"] = []

    def on_test_epoch_start(self) -> None:
        self._eval_images["test"] = []

    def _gathered(self, stage: str) -> list[tuple[Any, ImageBoxes, ImageBoxes]]:
        """Every rank's images in sample order, each once: the whole split, as one process sees it.

        A sample met twice (a padding DistributedSampler repeats samples to even out the
        shards) is kept once, so mAP equals the single-process figure either way.
        """
        records = [record for shard in self.gather_across_ranks(self._eval_images.pop(stage, [])) for record in shard]
        unique = {key: (key, gt, pred) for key, gt, pred in reversed(records)}
        return [unique[key] for key in sorted(unique)]

    def _finish(self, stage: str) -> None:
        records = self._gathered(stage)  # collective: every rank calls it, also one that evaluated nothing
        if not records:
            return
        result = evaluate_detections([gt for _, gt, _ in records], [pred for _, _, pred in records], self.class_names)
        self.results[stage] = result
        scalars = {"precision": result.precision, "recall": result.recall, "map50": result.map50, "map50_95": result.map50_95}
        self.final_metrics[stage] = {**scalars, "per_class": result.per_class}
        self.log_dict({f"{stage}/{key}": value for key, value in scalars.items()})

    def on_validation_epoch_end(self) -> None:
        self._finish("val")

    def on_test_epoch_end(self) -> None:
        self._finish("test")

    def save_plots(self, stage: str, directory: Path) -> list[Path]:
        if stage not in self.results:
            return []
        return save_detection_plots(self.results[stage], directory, prefix=f"{stage}_")

    # ------------------------------------------------------------------ export
    def export_model(self) -> nn.Module:
        network = copy.deepcopy(self.model).cpu().float().to(memory_format=torch.contiguous_format)
        return DecodedDetector(fuse_model(network)).eval()

    def export_example_input(self, batch_size: int = 1) -> torch.Tensor:
        return torch.rand(batch_size, 3, self.hparams.imgsz, self.hparams.imgsz)

    def export_output_names(self) -> list[str]:
        return ["predictions"]

    def export_metadata(self) -> dict[str, str]:
        hp = self.hparams
        return {
            "class_names": json.dumps(self.class_names),
            "strides": json.dumps(list(self.model.strides)),
            "output_format": "predictions (N, 4 + nc, anchors): cx, cy, w, h in input pixels, then sigmoid class scores",
            "conf_threshold": json.dumps(hp.conf_threshold),
            "iou_threshold": json.dumps(hp.iou_threshold),
            "max_detections": json.dumps(hp.max_detections),
            "soft_nms": json.dumps(hp.soft_nms),
            "soft_nms_sigma": json.dumps(hp.soft_nms_sigma),
            "letterbox": "centred, aspect kept, pad 114",
            "letterbox_pad": "114",
            "architecture": json.dumps(describe_architecture(hp.get("architecture", "yolov8"), hp.scale, hp.head, hp.structure, hp.trim_heads, hp.reg_max, hp.box_loss, self.model, hp.get("network"))),
            **({SEMANTIC_LIBRARY_KEY: SemanticLibrary.from_mapping(hp.semantic_library).to_json()}
               if hp.get("semantic_library") else {}),
        }

    def tensorboard_samples(self, batch) -> dict[str, torch.Tensor]:
        images = batch[0] if isinstance(batch, list | tuple) else batch
        return {f"samples/{i}": image.detach().cpu() for i, image in enumerate(self.network_input(images[:4]).float())}
