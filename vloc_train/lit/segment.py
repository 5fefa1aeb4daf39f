"""The segmentation family (seed 003) as a Lightning module: YOLOv5s + PSPNet / DeepLabV3+ / BiSeNetV2.

One module serves three modes, chosen by the class counts:

- multi-task (``seg_classes > 0`` and ``det_classes > 0``): detections and pixel classes from
  one network, loss = ``seg_weight`` x segmentation + ``det_weight`` x detection;
- segmentation only (``det_classes = 0``);
- detection only (``seg_classes = 0``): the plain ``yolov5s`` / ``yolov5n`` rows.

Validation and test report ``miou``, ``pixel_acc`` (+ ``iou_<class>``) for segmentation, and
``precision``, ``recall``, ``map50``, ``map50_95`` for detection (COCO mAP by the project's
:func:`vloc_train.metrics.detection.evaluate_detections`, which matches pycocotools; precision /
recall at ``conf_threshold``, IoU 0.5). Segmentation scores are computed at the network
resolution. The monitor is ``val/miou`` (``val/map50_95`` without a segmentation head).

Under DDP the metrics are those of the whole split: the ranks' confusion matrices are summed
(all_reduce) and their per-image detections gathered before anything is computed, logged or
written; the datamodule's unpadded evaluation sampler gives each image to one rank.

Class counts left ``null`` are taken from the datamodule's dataset at setup; counts that
disagree with the dataset (e.g. a checkpoint trained on another set) are refused.
"""

from __future__ import annotations

import copy
import json
import logging
import math
from pathlib import Path

import numpy as np
import torch
from torch import nn
from vloc_runtime.formats import FormatError
from vloc_runtime.segmentation import default_palette

from vloc_train.lit.base import VlocModule
from vloc_train.losses.segmentation import SegmentationLoss
from vloc_train.losses.yolov5_detection import YoloV5DetectionLoss
from vloc_train.metrics.detection import ImageBoxes, evaluate_detections
from vloc_train.metrics.segmentation import SegmentationScores, save_overlay_png
from vloc_train.models.blocks import fuse_model
from vloc_train.models.box_ops import batched_nms, box_iou, xywh_to_xyxy
from vloc_train.models.segmentation import MultiTaskExport, YoloV5MultiTask

log = logging.getLogger(__name__)

STAGES = ("val", "test")
OVERLAY_SAMPLES = 6


def detections_from_decoded(decoded: torch.Tensor, conf_threshold: float, iou_threshold: float, soft: bool,
                            sigma: float = 0.5, max_candidates: int = 1000, max_detections: int = 300) -> list[torch.Tensor]:
    """(N, A, 5 + nc) decoded head output -> per image (K, 6) x1, y1, x2, y2, score, class (input pixels).

    Score = objectness x best class score, as the runtime computes it.
    """
    results = []
    for image in decoded:
        class_scores = image[:, 5:] * image[:, 4:5] if image.shape[1] > 5 else image[:, 4:5]
        scores, class_ids = class_scores.max(dim=1)
        keep = scores > conf_threshold
        boxes, scores, class_ids = xywh_to_xyxy(image[keep, :4]), scores[keep], class_ids[keep]
        if scores.numel() > max_candidates:
            top = scores.topk(max_candidates).indices
            boxes, scores, class_ids = boxes[top], scores[top], class_ids[top]
        kept, kept_scores = batched_nms(boxes, scores, class_ids, iou_threshold, soft, sigma)
        kept, kept_scores = kept[:max_detections], kept_scores[:max_detections]
        results.append(torch.cat((boxes[kept], kept_scores[:, None], class_ids[kept, None].to(boxes.dtype)), dim=1))
    return results


def precision_recall_at(detections: list[torch.Tensor], targets: list[torch.Tensor], conf_threshold: float,
                        iou_threshold: float = 0.5) -> tuple[int, int, int]:
    """(true positives, detections, ground-truth boxes) with greedy same-class matching by score."""
    true_positive = predicted = actual = 0
    for found, truth in zip(detections, targets):
        found = found[found[:, 4] >= conf_threshold]
        predicted += len(found)
        actual += len(truth)
        if not len(found) or not len(truth):
            continue
        ious = box_iou(found[:, :4], truth[:, 1:5])
        same_class = found[:, 5:6].long() == truth[None, :, 0].long()
        ious = torch.where(same_class, ious, torch.zeros_like(ious))
        used = torch.zeros(len(truth), dtype=torch.bool)
        for row in torch.argsort(found[:, 4], descending=True):
            candidates = torch.where(used, torch.zeros_like(ious[row]), ious[row])
            best = int(torch.argmax(candidates))
            if candidates[best] >= iou_threshold:
                used[best] = True
                true_positive += 1
    return true_positive, predicted, actual


class SegmentationModule(VlocModule):
    """YOLOv5 multi-task network (Detect head and/or a segmentation head) with its losses and metrics.

    Args:
        seg_classes / det_classes: class counts (0 switches the part off; null = from the dataset).
        class_names / box_names / palette / ignore_index: dataset facts, filled from the datamodule when null.
        scale: YOLOv5 scale (n, s, ...). head: psp | deeplabv3p | bisenetv2.
        head_channels: width of the head's main layer (PSPNet's 3x3 conv 512, DeepLabV3+'s ASPP/decoder 256,
            BiSeNetV2's C_t 1024). aux_weight: weight of each training-only head's loss (PSPNet's auxiliary
            head 0.4, BiSeNetV2's four boosters 1.0); 0 builds none.
        output_stride: DeepLabV3+ ASPP stride (16: dilations 6/12/18, 8: 12/24/36).
        seg_weight / det_weight: multi-task loss weights. box_loss: giou (seed 003) | ciou.
        optimizer: sgd | adamw; lr, momentum, weight_decay; warmup_epochs then cosine to lr * min_lr_ratio.
        input_size: [height, width] of the network (must match the datamodule).
        conf_threshold / iou_threshold / nms (soft | standard) / soft_nms_sigma: detection post-processing.
        export_seg_output: logits | class_ids, the segmentation output of the ONNX file.
        bn_momentum: override YOLO's slow BatchNorm momentum (0.03); short CPU runs need ~0.1 so the
            running statistics used in validation keep up with the weights.
    """

    task = "segment"
    monitor = "val/miou"
    monitor_mode = "max"
    runtime_pipeline = "vloc_runtime.segmentation:Segmenter"

    def __init__(
        self,
        seg_classes: int | None = None,
        det_classes: int | None = None,
        class_names: list[str] | None = None,
        box_names: list[str] | None = None,
        palette: list[list[int]] | None = None,
        ignore_index: int | None = 255,
        scale: str = "s",
        head: str = "psp",
        head_channels: int = 512,
        aux_weight: float = 0.4,
        output_stride: int = 16,
        seg_weight: float = 1.0,
        det_weight: float = 1.0,
        box_loss: str = "giou",
        optimizer: str = "sgd",
        lr: float = 0.01,
        momentum: float = 0.937,
        weight_decay: float = 5e-4,
        warmup_epochs: int = 1,
        min_lr_ratio: float = 0.01,
        input_size: list[int] | int = (256, 256),
        conf_threshold: float = 0.25,
        iou_threshold: float = 0.45,
        nms: str = "soft",
        soft_nms_sigma: float = 0.5,
        export_seg_output: str = "logits",
        bn_momentum: float | None = None,
    ):
        super().__init__()
        self.save_hyperparameters()
        if optimizer not in ("sgd", "adamw"):
            raise ValueError(f"optimizer must be 'sgd' or 'adamw', got {optimizer!r}")
        if nms not in ("soft", "standard"):
            raise ValueError(f"nms must be 'soft' or 'standard', got {nms!r}")
        size = [input_size, input_size] if isinstance(input_size, int) else list(input_size)
        if len(size) != 2 or any(int(v) % 32 for v in size):
            raise ValueError(f"input_size must be [height, width], multiples of 32, got {input_size}")
        self.input_size = (int(size[0]), int(size[1]))
        self.network: YoloV5MultiTask | None = None
        self.seg_loss: SegmentationLoss | None = None
        self.det_loss: YoloV5DetectionLoss | None = None
        if seg_classes is not None and det_classes is not None:
            self._build()
        if seg_classes == 0:  # detection-only rows are judged by mAP
            self.monitor = "val/map50_95"
        self._scores: dict[str, SegmentationScores] = {}
        self._seen: dict[str, set] = {}  # sample indices (or paths) scored per stage on this rank
        self._detections: dict[str, list] = {stage: [] for stage in STAGES}
        self._samples: dict[str, list] = {stage: [] for stage in STAGES}
        self.results: dict[str, dict] = {}

    # ------------------------------------------------------------------ construction
    def _build(self) -> None:
        hp = self.hparams
        self.network = YoloV5MultiTask(int(hp.seg_classes), int(hp.det_classes), hp.scale, hp.head, hp.head_channels,
                                       aux_head=hp.aux_weight > 0, output_stride=hp.output_stride)
        if hp.bn_momentum is not None:
            for module in self.network.modules():
                if isinstance(module, nn.BatchNorm2d):
                    module.momentum = float(hp.bn_momentum)
        if hp.seg_classes > 0:
            self.seg_loss = SegmentationLoss(hp.ignore_index if hp.ignore_index is not None else -100, hp.aux_weight)
        if hp.det_classes > 0:
            detect = self.network.detect
            self.det_loss = YoloV5DetectionLoss(int(hp.det_classes), detect.anchors, detect.strides, hp.box_loss)

    @property
    def has_segmentation(self) -> bool:
        return bool(self.hparams.seg_classes)

    @property
    def has_detection(self) -> bool:
        return bool(self.hparams.det_classes)

    def setup(self, stage: str | None = None) -> None:
        datamodule = getattr(self.trainer, "datamodule", None) if self._trainer is not None else None
        if datamodule is None or not hasattr(datamodule, "describe"):
            if self.network is None:
                raise ValueError("seg_classes / det_classes are null and no segmentation datamodule gives them")
            return
        info = datamodule.describe()
        self._check_against_dataset(info)
        if self.network is None:
            self._build()
        if tuple(getattr(datamodule, "input_size", self.input_size)) != self.input_size:
            raise ValueError(f"model input_size {list(self.input_size)} differs from the datamodule's image_size "
                             f"{list(datamodule.input_size)}; set both to the same [height, width]")

    def _check_against_dataset(self, info: dict) -> None:
        hp = self.hparams
        where = info["yaml_path"]
        for count_key, names_key, dataset_names in (("seg_classes", "class_names", info["class_names"]),
                                                    ("det_classes", "box_names", info["box_names"])):
            count = hp[count_key]
            if count is None:
                hp[count_key] = len(dataset_names)
            elif count > 0 and count != len(dataset_names):
                raise FormatError(where, f"the model has {count_key}={count} (checkpoint/config) but the dataset has "
                                         f"{len(dataset_names)} ({', '.join(dataset_names) or 'none'}); train a model "
                                         f"for this dataset or pass the matching data config")
            if count != 0 and hp[names_key] is None:
                hp[names_key] = list(dataset_names)
            elif count and hp[names_key] is not None and list(hp[names_key]) != list(dataset_names):
                log.warning("%s names %s differ from the dataset's %s", names_key, hp[names_key], dataset_names)
        if hp.palette is None:
            hp.palette = info["palette"]
        if hp.ignore_index != info["ignore_index"] and info["ignore_index"] is not None:
            raise FormatError(where, f"dataset ignore_index {info['ignore_index']} differs from the model's {hp.ignore_index}")

    # ------------------------------------------------------------------ steps
    def forward(self, images: torch.Tensor) -> dict:
        return self.network(images)

    def _losses(self, outputs: dict, batch: dict) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        total = torch.zeros((), device=batch["image"].device)
        parts: dict[str, torch.Tensor] = {}
        if self.seg_loss is not None:
            seg_total, seg_parts = self.seg_loss(outputs["seg"], batch["mask"], outputs.get("aux"))
            total = total + self.hparams.seg_weight * seg_total
            parts.update(seg_parts)
        if self.det_loss is not None and isinstance(outputs.get("detect"), list):
            det_total, det_parts = self.det_loss(outputs["detect"], batch["boxes"], self.input_size)
            total = total + self.hparams.det_weight * det_total
            parts.update(det_parts)
        return total, parts

    def training_step(self, batch: dict, batch_index: int) -> torch.Tensor:
        loss, parts = self._losses(self(batch["image"]), batch)
        size = batch["image"].shape[0]
        self.log("train/loss", loss, prog_bar=True, on_step=True, on_epoch=True, batch_size=size)
        self.log_dict({f"train/loss_{k}": v for k, v in parts.items()}, on_step=False, on_epoch=True, batch_size=size)
        return loss

    def on_train_epoch_start(self) -> None:
        datamodule = getattr(self.trainer, "datamodule", None)
        if datamodule is not None and hasattr(datamodule, "set_epoch"):
            datamodule.set_epoch(self.current_epoch)

    def _eval_step(self, stage: str, batch: dict) -> None:
        outputs = self(batch["image"])  # eval mode: decoded detections, no aux
        if self.has_segmentation:
            prediction = outputs["seg"].argmax(dim=1)
            if stage not in self._scores:
                names = self.hparams.class_names or [str(i) for i in range(self.hparams.seg_classes)]
                self._scores[stage] = SegmentationScores(int(self.hparams.seg_classes), self.hparams.ignore_index, names)
            self._scores[stage].update(prediction, batch["mask"])
            self._seen.setdefault(stage, set()).update(batch["index"].tolist() if "index" in batch else batch["path"])
            loss = nn.functional.cross_entropy(outputs["seg"], batch["mask"],
                                               ignore_index=self.hparams.ignore_index if self.hparams.ignore_index is not None else -100)
            self.log(f"{stage}/loss", loss, on_epoch=True, batch_size=batch["image"].shape[0], sync_dist=True)
            if len(self._samples[stage]) < OVERLAY_SAMPLES:
                for image, pred, mask in zip(batch["image"], prediction, batch["mask"]):
                    if len(self._samples[stage]) < OVERLAY_SAMPLES:
                        self._samples[stage].append((image.cpu(), pred.cpu(), mask.cpu()))
        if self.has_detection:
            found = detections_from_decoded(outputs["detect"], 0.001, self.hparams.iou_threshold,
                                            self.hparams.nms == "soft", self.hparams.soft_nms_sigma)
            height, width = self.input_size
            scale = torch.tensor([width, height, width, height], device=batch["boxes"].device)
            sample_indices = batch["index"].tolist() if "index" in batch else list(batch["path"])
            for index, detections in enumerate(found):
                truth = batch["boxes"][batch["boxes"][:, 0] == index]
                truth_xyxy = xywh_to_xyxy(truth[:, 2:6] * scale)
                self._detections[stage].append((sample_indices[index], detections.cpu(),
                                                torch.cat((truth[:, 1:2], truth_xyxy), dim=1).cpu()))

    def validation_step(self, batch: dict, batch_index: int) -> None:
        self._eval_step("val", batch)

    def test_step(self, batch: dict, batch_index: int) -> None:
        self._eval_step("test", batch)

    # ------------------------------------------------------------------ metrics
    def _gathered_detections(self, stage: str) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """(detections, truth) of every rank's images in sample order, each image once."""
        records = [record for shard in self.gather_across_ranks(self._detections[stage]) for record in shard]
        self._detections[stage] = []
        unique = {key: (found, truth) for key, found, truth in reversed(records)}  # a padded sampler's repeats count once
        return [unique[key] for key in sorted(unique)]

    def _detection_metrics(self, stage: str) -> dict[str, float]:
        pairs = self._gathered_detections(stage)  # collective: every rank calls it
        if not pairs:
            return {}
        names = list(self.hparams.box_names or [str(i) for i in range(int(self.hparams.det_classes))])
        result = evaluate_detections(
            [ImageBoxes(t[:, 1:5].double().numpy(), t[:, 0].long().numpy()) for _, t in pairs],
            [ImageBoxes(d[:, :4].double().numpy(), d[:, 5].long().numpy(), d[:, 4].double().numpy()) for d, _ in pairs],
            names,
        )
        true_positive, predicted, actual = precision_recall_at([d for d, _ in pairs], [t for _, t in pairs],
                                                               self.hparams.conf_threshold)
        return {
            "precision": true_positive / predicted if predicted else 0.0,
            "recall": true_positive / actual if actual else 0.0,
            "map50": result.map50,
            "map50_95": result.map50_95,
        }

    def _summed_confusion(self, stage: str) -> tuple[SegmentationScores | None, int]:
        """This stage's scores with the confusion matrix summed over the ranks, and the images they cover.

        Exact when each image was evaluated on one rank (the datamodule's unpadded sampler);
        a padded sampler's repeats are counted and reported.
        """
        scores = self._scores.pop(stage, None)
        seen = self._seen.pop(stage, set())
        if not self.has_segmentation:
            return None, 0
        if scores is None:
            names = self.hparams.class_names or [str(i) for i in range(self.hparams.seg_classes)]
            scores = SegmentationScores(int(self.hparams.seg_classes), self.hparams.ignore_index, names)
        scores.confusion = self.sum_across_ranks(torch.from_numpy(scores.confusion)).numpy()
        images = [key for shard in self.gather_across_ranks(sorted(seen)) for key in shard]
        if len(images) != len(set(images)):
            log.warning("%s: %d image(s) were evaluated on more than one rank (a padding DistributedSampler); "
                        "mIoU counts them twice", stage, len(images) - len(set(images)))
        return scores, len(images)

    def _finish(self, stage: str) -> None:
        metrics: dict[str, float] = {}
        extra: dict = {}
        scores, images = self._summed_confusion(stage)  # collective: every rank calls it
        if scores is not None and images:
            result = scores.compute()
            metrics.update(miou=result["miou"], pixel_acc=result["pixel_acc"])
            extra["iou_per_class"] = result["iou_per_class"]
            for name, value in result["iou_per_class"].items():
                if value is not None:
                    metrics[f"iou_{name}"] = value
        metrics.update(self._detection_metrics(stage))
        if not metrics:
            return
        self.final_metrics[stage] = {k: float(v) for k, v in metrics.items()}
        self.results[stage] = {**extra, "samples": self._samples[stage]}
        self._samples[stage] = []
        if not (self._trainer is not None and self.trainer.sanity_checking):
            self.log_dict({f"{stage}/{k}": v for k, v in metrics.items() if math.isfinite(v)})

    def on_validation_epoch_end(self) -> None:
        self._finish("val")

    def on_test_epoch_end(self) -> None:
        self._finish("test")

    # ------------------------------------------------------------------ prediction (training side)
    @torch.no_grad()
    def predict_image(self, image_bgr: np.ndarray, conf_threshold: float | None = None) -> tuple[np.ndarray | None, np.ndarray]:
        """Class ids (H, W) at the image's own resolution and boxes (K, 6) in its pixels, with PyTorch.

        The same preprocessing as the runtime; logits are resized bilinearly (half-pixel centres)
        before the argmax. The reference the runtime's parity test compares against.
        """
        from vloc_runtime.segmentation import prepare_segmentation_image

        was_training = self.training
        self.eval()
        height, width = image_bgr.shape[:2]
        tensor = torch.from_numpy(prepare_segmentation_image(image_bgr, self.input_size))[None].to(self.device)
        outputs = self.network(tensor)
        class_ids = None
        if "seg" in outputs:
            logits = nn.functional.interpolate(outputs["seg"], size=(height, width), mode="bilinear", align_corners=False)
            class_ids = logits.argmax(dim=1)[0].to(torch.uint8).cpu().numpy()
        boxes = torch.zeros(0, 6)
        if "detect" in outputs:
            threshold = self.hparams.conf_threshold if conf_threshold is None else conf_threshold
            boxes = detections_from_decoded(outputs["detect"], threshold, self.hparams.iou_threshold,
                                            self.hparams.nms == "soft", self.hparams.soft_nms_sigma)[0].cpu()
            boxes = boxes[boxes[:, 4] > threshold]
            scale = torch.tensor([width / self.input_size[1], height / self.input_size[0]] * 2)
            boxes[:, :4] *= scale
        self.train(was_training)
        return class_ids, boxes.numpy()

    # ------------------------------------------------------------------ optimisation
    def configure_optimizers(self):
        hp = self.hparams
        decay, no_decay = [], []
        for name, parameter in self.named_parameters():
            (no_decay if parameter.ndim <= 1 or name.endswith(".bias") else decay).append(parameter)
        groups = [{"params": decay, "weight_decay": hp.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
        if hp.optimizer == "sgd":
            optimizer = torch.optim.SGD(groups, lr=hp.lr, momentum=hp.momentum, nesterov=True)
        else:
            optimizer = torch.optim.AdamW(groups, lr=hp.lr, betas=(hp.momentum, 0.999))
        epochs = max(int(self.trainer.max_epochs or 1), 1) if self._trainer is not None else 1
        warmup, floor = hp.warmup_epochs, hp.min_lr_ratio

        def factor(epoch: int) -> float:
            if epoch < warmup:
                return (epoch + 1) / (warmup + 1)
            progress = (epoch - warmup) / max(epochs - warmup, 1)
            return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))

        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, factor)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "epoch"}}

    # ------------------------------------------------------------------ export
    def export_model(self) -> nn.Module:
        if self.network is None:
            raise ValueError("the network is not built (class counts unknown); load a trained checkpoint")
        network = fuse_model(copy.deepcopy(self.network).cpu().remove_training_heads())
        return MultiTaskExport(network, self.hparams.export_seg_output).eval()

    def export_example_input(self, batch_size: int = 1) -> torch.Tensor:
        return torch.rand(batch_size, 3, *self.input_size)

    def export_output_names(self) -> list[str]:
        names = ["detections"] if self.has_detection else []
        if self.has_segmentation:
            names.append("seg_logits" if self.hparams.export_seg_output == "logits" else "seg_class_ids")
        return names

    def export_metadata(self) -> dict[str, str]:
        hp = self.hparams
        metadata = {
            "input_size": json.dumps(list(self.input_size)),
            "input_format": "RGB",
            "normalisation": json.dumps({"scale": 1.0 / 255.0, "mean": [0.0, 0.0, 0.0], "std": [1.0, 1.0, 1.0],
                                         "resize": "stretch, bilinear"}),
            "architecture": f"yolov5{hp.scale}" + (f"_{hp.head}" if self.has_segmentation else ""),
            "outputs": json.dumps(self.export_output_names()),
        }
        if self.has_segmentation:
            names = list(hp.class_names or [str(i) for i in range(hp.seg_classes)])
            metadata.update(
                class_names=json.dumps(names),
                palette=json.dumps([list(map(int, c)) for c in (hp.palette or default_palette(len(names)))]),
                ignore_index=json.dumps(hp.ignore_index),
                seg_output=hp.export_seg_output,
            )
        if self.has_detection:
            box_names = list(hp.box_names or [str(i) for i in range(hp.det_classes)])
            metadata.update(
                box_class_names=json.dumps(box_names),
                strides=json.dumps(list(self.network.detect.strides)),
                anchors=json.dumps(self.network.detect.anchors.tolist()),
                detection_format="cx, cy, w, h (input pixels), objectness, class scores (sigmoid)",
                conf_threshold=repr(float(hp.conf_threshold)),
                iou_threshold=repr(float(hp.iou_threshold)),
                nms=hp.nms,
                soft_nms_sigma=repr(float(hp.soft_nms_sigma)),
            )
            if not self.has_segmentation:
                metadata["class_names"] = json.dumps(box_names)
        return metadata

    # ------------------------------------------------------------------ plots
    def save_plots(self, stage: str, directory: Path) -> list[Path]:
        result = self.results.get(stage)
        if not result:
            return []
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        written: list[Path] = []
        palette = self.hparams.palette or default_palette(int(self.hparams.seg_classes or 1))
        for index, (image, prediction, mask) in enumerate(result.get("samples", [])):
            bgr = np.ascontiguousarray((image.numpy().transpose(1, 2, 0)[..., ::-1] * 255).round().astype(np.uint8))
            written.append(save_overlay_png(directory / f"{stage}_overlay_{index}.png", bgr, prediction.numpy(),
                                            palette, mask.numpy(), self.hparams.ignore_index))
        iou = result.get("iou_per_class")
        if iou:
            import matplotlib

            matplotlib.use("Agg")
            import matplotlib.pyplot as plt

            names = list(iou)
            values = [iou[n] if iou[n] is not None else 0.0 for n in names]
            figure, axes = plt.subplots(figsize=(max(4, 0.6 * len(names)), 3.5))
            axes.bar(range(len(names)), values, color="tab:blue")
            axes.set_xticks(range(len(names)), names, rotation=45, ha="right")
            axes.set_ylim(0, 1)
            axes.set_ylabel("IoU")
            axes.set_title(f"{stage} per-class IoU (mIoU {self.final_metrics.get(stage, {}).get('miou', 0):.3f})")
            figure.tight_layout()
            path = directory / f"{stage}_iou_per_class.png"
            figure.savefig(path, dpi=100)
            plt.close(figure)
            written.append(path)
        return written
