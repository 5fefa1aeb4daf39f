"""The Siamese loop-closure task (seed 000) as a Lightning module.

Training minimises the paper's contrastive loss over pair distances, or (``loss``) a
metric-learning loss with in-batch mining (batch-hard triplet, multi-similarity:
:mod:`vloc_train.losses.metric_learning`) over pairs batches or place batches (P places x K
views from :class:`vloc_train.data.places_datamodule.PlaceDataModule`). Validation chooses the
distance threshold (best accuracy by default) and reports every pair metric at it; the
threshold is kept in a buffer, so it travels in the checkpoint, is reused unchanged on the
test set, and is written into the ONNX metadata for the runtime.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
from pathlib import Path

import numpy as np
import torch
from torch import nn

from vloc_train.lit.base import VlocModule
from vloc_train.losses.contrastive import contrastive_loss
from vloc_train.losses.metric_learning import PlaceLoss, labels_from_pairs, loss_spec
from vloc_train.metrics.pairs import THRESHOLD_CRITERIA, evaluate_pairs, pr_curve, roc_curve
from vloc_train.models.siamese import SiameseNetwork, fused_branch

log = logging.getLogger(__name__)

STAGES = ("val", "test")


class SiameseModule(VlocModule):
    """Siamese network + contrastive (or metric-learning) loss + pair metrics.

    Args:
        backbone: the feature extractor's spec, ``{_target_: <constructor>}`` (the model configs), or a
            built-in name: yolov5 | resnet18 | resnet50 | alexnet | googlenet (all from scratch).
        embedding_dim: length of the sigmoid embedding (the paper: 1000).
        distance: euclidean (the paper) | l2_euclidean | cosine.
        margin: contrastive-loss margin m (distance beyond which different places cost nothing).
        loss: "contrastive" (the paper's; the Table I rows keep it), "batch_hard_triplet" or
            "multi_similarity", or a mapping ``{name: ..., <options>}`` (configs/loss/*.yaml;
            options: triplet ``margin``, ``soft``; multi-similarity ``alpha``, ``beta``, ``base``,
            ``epsilon``; contrastive ``margin``, default the ``margin`` above). A pairs batch
            with the contrastive loss is scored pair by pair, as in the paper; every other
            combination embeds the whole batch and mines inside it.
        lr, momentum, weight_decay: SGD (the paper: lr 0.1).
        optimizer: "sgd" (the paper's; momentum/nesterov apply) or "adamw" (lr, weight_decay;
            the metric-learning recipes, which learn far faster with it in a CPU budget).
        scheduler: "cosine" (per epoch, to lr * min_lr_ratio) or "none".
        input_size: [height, width]; must match the datamodule's image_size.
        input_norm: "per_image" (each image standardised by its own channel mean/std: removes
            illumination and colour casts) or "fixed" (``mean``/``std``); inside the network, so
            in the ONNX file too. The paper does not say; per_image is this project's default.
        mean, std: the "fixed" normalisation (default 0 and 1: plain RGB in [0, 1]).
        pool_grid: [rows, columns] of the head's average pooling, each cell its own features in
            the embedding's linear layer ([1, 1]: the paper's global average).
        pooling: "avg" (the paper's) or "gem" (generalised mean, p learnt from 3).
        embedding_activation: "sigmoid" (the paper's) or "none" (a linear embedding; with
            ``l2_euclidean`` it can use the whole unit sphere, not only the positive orthant).
        threshold_criterion: what the validation threshold maximises (accuracy | f1 | youden).
        bn_momentum: BatchNorm running-statistics momentum for every BN layer (None: the
            backbone's own, 0.03 for YOLO blocks). Short CPU runs need a faster one (e.g. 0.1):
            with few steps, slow running statistics leave eval-mode features off-scale, the
            sigmoid head saturates and every validation distance collapses towards 0.
    """

    task = "siamese"
    monitor = "val/auc_roc"
    monitor_mode = "max"
    runtime_pipeline = "vloc_runtime.embedding:SiameseEmbedder"
    # Chosen by validation, not learnt: the EMA callback keeps it out of the average.
    ema_carried_buffers = ("distance_threshold",)

    def __init__(
        self,
        backbone: str = "yolov5",
        embedding_dim: int = 1000,
        distance: str = "euclidean",
        margin: float = 5.0,
        lr: float = 0.1,
        momentum: float = 0.0,
        weight_decay: float = 0.0,
        nesterov: bool = False,
        scheduler: str = "cosine",
        warmup_epochs: int = 0,
        min_lr_ratio: float = 0.01,
        input_size: list[int] | int = 224,
        mean: list[float] | None = None,
        std: list[float] | None = None,
        threshold_criterion: str = "accuracy",
        yolo_scale: str = "s",
        bn_momentum: float | None = None,
        input_norm: str = "per_image",
        loss: str | dict | None = "contrastive",
        optimizer: str = "sgd",
        pool_grid: list[int] | tuple[int, int] = (1, 1),
        pooling: str = "avg",
        embedding_activation: str = "sigmoid",
    ):
        super().__init__()
        self.save_hyperparameters()
        loss_name, loss_options = loss_spec(loss)
        if loss_name == "contrastive":
            loss_options.setdefault("margin", margin)
        self.place_loss = PlaceLoss(loss_name, distance, **loss_options)
        if threshold_criterion not in THRESHOLD_CRITERIA:
            raise ValueError(f"threshold_criterion must be one of {', '.join(THRESHOLD_CRITERIA)}, got {threshold_criterion!r}")
        if optimizer not in ("sgd", "adamw"):
            raise ValueError(f"optimizer must be 'sgd' or 'adamw', got {optimizer!r}")
        if scheduler not in ("cosine", "none"):
            raise ValueError(f"scheduler must be 'cosine' or 'none', got {scheduler!r}")
        size = [input_size, input_size] if isinstance(input_size, int) else list(input_size)
        if len(size) != 2:
            raise ValueError(f"input_size must be one int or [height, width], got {input_size}")
        self.input_size = (int(size[0]), int(size[1]))
        self.mean = list(mean) if mean is not None else [0.0, 0.0, 0.0]
        self.std = list(std) if std is not None else [1.0, 1.0, 1.0]
        if len(pool_grid) != 2:
            raise ValueError(f"pool_grid must be [rows, columns], got {list(pool_grid)}")
        self.network = SiameseNetwork(backbone, embedding_dim, distance, self.mean, self.std, yolo_scale, input_norm,
                                      tuple(pool_grid), pooling, embedding_activation)
        if bn_momentum is not None:
            if not 0.0 < bn_momentum <= 1.0:
                raise ValueError(f"bn_momentum must be in (0, 1], got {bn_momentum}")
            for layer in self.network.modules():
                if isinstance(layer, nn.modules.batchnorm._BatchNorm):
                    layer.momentum = bn_momentum
        # NaN until the first validation epoch chooses it; saved in every checkpoint.
        self.register_buffer("distance_threshold", torch.tensor(float("nan"), dtype=torch.float64))
        self._outputs: dict[str, list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]] = {stage: [] for stage in STAGES}
        self.evaluations: dict[str, dict] = {}
        # Where the test stage's threshold comes from; "validation" once a validation epoch chose it.
        self.threshold_source = "checkpoint"

    # ------------------------------------------------------------------ steps
    def forward(self, images_a: torch.Tensor, images_b: torch.Tensor) -> torch.Tensor:
        return self.network(images_a, images_b)[2]

    def _pairs_loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """(loss, pair distances) of a pairs batch: the paper's per-pair contrastive loss, or the
        configured metric loss over all images of the batch (pair labels -> place labels)."""
        embedding_a, embedding_b, distance = self.network(batch["image_a"], batch["image_b"])
        if self.place_loss.name == "contrastive":
            return contrastive_loss(distance, batch["label"], self.place_loss.options["margin"]), distance
        labels = labels_from_pairs(batch["label"])
        return self.place_loss(torch.cat([embedding_a, embedding_b]), labels), distance

    def training_step(self, batch: dict[str, torch.Tensor], batch_index: int) -> torch.Tensor:
        if "images" in batch:  # a place batch: P places x K views
            loss = self.place_loss(self.network.embed(batch["images"]), batch["places"])
            size = batch["images"].shape[0]
        else:
            loss, distance = self._pairs_loss(batch)
            size = distance.shape[0]
        self.log("train/loss", loss, prog_bar=True, on_step=True, on_epoch=True, batch_size=size)
        return loss

    def _eval_step(self, stage: str, batch: dict[str, torch.Tensor]) -> None:
        loss, distance = self._pairs_loss(batch)
        self.log(f"{stage}/loss", loss, on_epoch=True, batch_size=distance.shape[0], sync_dist=True)
        self._outputs[stage].append((distance.detach().double(), batch["label"].detach(), batch["index"].detach()))

    def validation_step(self, batch: dict[str, torch.Tensor], batch_index: int) -> None:
        self._eval_step("val", batch)

    def test_step(self, batch: dict[str, torch.Tensor], batch_index: int) -> None:
        self._eval_step("test", batch)

    # ------------------------------------------------------------------ metrics
    def _gathered(self, stage: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(labels, distances, pair indices) of every rank's pairs, in pair order, each pair once.

        A collective under DDP (every rank calls it). The shards may differ in length (an
        unpadded sampler) and may overlap (Lightning's DistributedSampler repeats pairs to even
        them out): the pairs are gathered as variable-length arrays and a repeated pair index
        is kept once, so the metrics equal a single-process run's.
        """
        outputs = self._outputs[stage]
        self._outputs[stage] = []
        local = (
            np.concatenate([o[0].cpu().numpy() for o in outputs]) if outputs else np.zeros(0, dtype=np.float64),
            np.concatenate([o[1].cpu().numpy() for o in outputs]) if outputs else np.zeros(0, dtype=np.int64),
            np.concatenate([o[2].cpu().numpy() for o in outputs]) if outputs else np.zeros(0, dtype=np.int64),
        )
        shards = self.gather_across_ranks(local)
        distances, labels, indices = (np.concatenate([shard[part] for shard in shards]) for part in range(3))
        _, unique = np.unique(indices, return_index=True)
        return labels[unique].astype(np.int64), distances[unique], indices[unique]

    def _finish(self, stage: str) -> None:
        labels, distances, indices = self._gathered(stage)
        if labels.size == 0:
            return
        if labels.sum() in (0, labels.size):
            log.warning("%s pairs are all of one class; ROC/PR metrics are undefined (NaN)", stage)
        threshold: float | None = None
        if stage == "test":
            threshold = float(self.distance_threshold)
            if not math.isfinite(threshold):
                log.warning("no validation threshold in this checkpoint; choosing it on the test pairs (optimistic)")
                threshold = None
            else:
                log.info("test pairs scored at distance threshold %.6g (from %s)", threshold, self.threshold_source)
        evaluation = evaluate_pairs(labels, distances, threshold, self.hparams.threshold_criterion)
        if stage == "val":
            self.distance_threshold.fill_(evaluation.metrics["threshold"])
            self.threshold_source = "validation"
        (tn, fp), (fn, tp) = evaluation.confusion.tolist()
        metrics = {**evaluation.metrics, "tp": float(tp), "fp": float(fp), "tn": float(tn), "fn": float(fn)}
        self.final_metrics[stage] = {key: float(value) for key, value in metrics.items()}
        self.evaluations[stage] = {"labels": labels, "distances": distances, "indices": indices, "confusion": evaluation.confusion}
        self.log_dict({f"{stage}/{key}": value for key, value in metrics.items() if math.isfinite(value)}, sync_dist=False)
        if not (self.trainer is not None and self.trainer.sanity_checking):
            self._log_figures(stage)

    def on_validation_epoch_end(self) -> None:
        self._finish("val")

    def on_test_epoch_end(self) -> None:
        self._finish("test")

    # ------------------------------------------------------------------ optimisation
    def configure_optimizers(self):
        if self.hparams.optimizer == "adamw":
            optimizer = torch.optim.AdamW(self.parameters(), lr=self.hparams.lr, weight_decay=self.hparams.weight_decay)
        else:
            optimizer = torch.optim.SGD(
                self.parameters(), lr=self.hparams.lr, momentum=self.hparams.momentum, weight_decay=self.hparams.weight_decay, nesterov=self.hparams.nesterov
            )
        if self.hparams.scheduler == "none":
            return optimizer
        epochs = max(int(self.trainer.max_epochs or 1), 1) if self.trainer is not None else 1
        warmup = self.hparams.warmup_epochs
        floor = self.hparams.min_lr_ratio

        def factor(epoch: int) -> float:
            if epoch < warmup:
                return (epoch + 1) / (warmup + 1)
            progress = (epoch - warmup) / max(epochs - warmup, 1)
            return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))

        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, factor)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "epoch"}}

    def tensorboard_samples(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The first pairs of a batch, side by side, titled by their label."""
        samples = {}
        for index in range(min(4, batch["label"].shape[0])):
            pair = torch.cat([batch["image_a"][index], batch["image_b"][index]], dim=2).detach().float().cpu()
            kind = "same" if batch["label"][index] > 0.5 else "different"
            samples[f"pairs/{index}_{kind}"] = pair.clamp(0, 1)
        return samples

    # ------------------------------------------------------------------ export
    def export_model(self) -> nn.Module:
        return fused_branch(self.network.branch)

    def export_example_input(self, batch_size: int = 1) -> torch.Tensor:
        return torch.rand(batch_size, 3, *self.input_size)

    def export_output_names(self) -> list[str]:
        return ["embedding"]

    def export_metadata(self) -> dict[str, str]:
        threshold = float(self.distance_threshold)
        if not math.isfinite(threshold):
            # An untrained network (vloc-bench) has none; the runtime then asks for --threshold.
            log.warning("no validation distance threshold yet; exporting distance_threshold=nan")
        return {
            "embedding_dim": str(self.hparams.embedding_dim),
            "distance": self.hparams.distance,
            "distance_threshold": repr(threshold) if math.isfinite(threshold) else "NaN",
            "input_size": json.dumps(list(self.input_size)),
            "normalisation": json.dumps({"scale": 1.0 / 255.0, "mode": self.hparams.input_norm, "mean": self.mean, "std": self.std, "applied": "inside the network"}),
            "backbone": self.network.branch.backbone_name,  # the built-in name, or the constructor's _target_
            "threshold_criterion": self.hparams.threshold_criterion,
        }

    def prepare_untrained_export(self) -> None:
        # vloc-bench exports untrained models: half the margin stands in for the validation threshold.
        if not math.isfinite(float(self.distance_threshold)):
            self.distance_threshold.fill_(0.5 * float(self.hparams.margin))

    # ------------------------------------------------------------------ plots
    def _figures(self, stage: str) -> dict:
        import matplotlib

        matplotlib.use("Agg")
        from matplotlib import pyplot as plt

        evaluation = self.evaluations[stage]
        labels, distances = evaluation["labels"], evaluation["distances"]
        figures = {}
        if 0 < labels.sum() < labels.size:
            fpr, tpr, _ = roc_curve(labels, distances)
            metrics = self.final_metrics[stage]
            figure, axes = plt.subplots(figsize=(4.5, 4.5))
            axes.plot(fpr, tpr, label=f"AUC {metrics['auc_roc']:.4f}")
            axes.plot([0, 1], [0, 1], "--", color="grey", linewidth=0.8)
            axes.set(xlabel="false-positive rate", ylabel="true-positive rate (recall)", title=f"ROC ({stage})", xlim=(0, 1), ylim=(0, 1.02))
            axes.legend(loc="lower right")
            figures["roc"] = figure
            precision, recall, _ = pr_curve(labels, distances)
            figure, axes = plt.subplots(figsize=(4.5, 4.5))
            axes.step(np.r_[0.0, recall], np.r_[1.0, precision], where="pre", label=f"AP {metrics['auc_pr']:.4f}")
            axes.set(xlabel="recall", ylabel="precision", title=f"precision-recall ({stage})", xlim=(0, 1), ylim=(0, 1.02))
            axes.legend(loc="lower left")
            figures["pr"] = figure
        matrix = evaluation["confusion"]
        figure, axes = plt.subplots(figsize=(4, 3.6))
        axes.imshow(matrix, cmap="Blues")
        for (row, column), count in np.ndenumerate(matrix):
            axes.text(column, row, str(count), ha="center", va="center", color="black")
        axes.set_xticks([0, 1], ["different", "same"])
        axes.set_yticks([0, 1], ["different", "same"])
        axes.set(xlabel="predicted", ylabel="true", title=f"confusion ({stage}, d <= {self.final_metrics[stage]['threshold']:.3g})")
        figures["confusion"] = figure
        return figures

    def _log_figures(self, stage: str) -> None:
        from lightning.pytorch.loggers import TensorBoardLogger

        loggers = [logger for logger in self.loggers if isinstance(logger, TensorBoardLogger)]
        if not loggers or stage not in self.evaluations:
            return
        from matplotlib import pyplot as plt

        for name, figure in self._figures(stage).items():
            for logger in loggers:
                logger.experiment.add_figure(f"{stage}/{name}", figure, global_step=self.global_step)
            plt.close(figure)

    def save_plots(self, stage: str, directory: Path) -> list[Path]:
        """ROC, PR and confusion-matrix PNGs plus ``<stage>_scores.csv`` (for ``vloc-metrics pairs``)."""
        if stage not in self.evaluations:
            return []
        from matplotlib import pyplot as plt
        from vloc_runtime.formats import atomic_write_bytes, atomic_write_text

        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        written: list[Path] = []
        for name, figure in self._figures(stage).items():
            buffer = io.BytesIO()
            figure.savefig(buffer, format="png", dpi=120, bbox_inches="tight")
            plt.close(figure)
            path = directory / f"{stage}_{name}.png"
            atomic_write_bytes(path, buffer.getvalue())
            written.append(path)
        scores = self._scores_csv(stage)
        if scores is not None:
            path = directory / f"{stage}_scores.csv"
            atomic_write_text(path, scores)
            written.append(path)
        return written

    def _scores_csv(self, stage: str) -> str | None:
        datamodule = getattr(self.trainer, "datamodule", None) if self._trainer is not None else None
        records = getattr(datamodule, "records", {}).get(stage) if datamodule is not None else None
        evaluation = self.evaluations[stage]
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(["image_a", "image_b", "label", "distance"])
        for label, distance, index in zip(evaluation["labels"], evaluation["distances"], evaluation["indices"]):
            if records is not None and index < len(records):
                names = (str(records[index].image_a), str(records[index].image_b))
            else:
                names = (f"pair{index}_a", f"pair{index}_b")
            writer.writerow([*names, int(label), f"{distance:.6g}"])
        return buffer.getvalue()
