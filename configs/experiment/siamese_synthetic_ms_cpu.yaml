# @package _global_
# Synthetic data only (the pairs set's places, configs/data/places_synthetic.yaml), multi-similarity loss
# and the real-change augmentation, at Nordland's 32x64 input so the model can be evaluated there
# unseen: validation and test are the synthetic set's; Nordland is never looked at in training.
#   vloc-train experiment=siamese_synthetic_ms_cpu
#   vloc-eval ckpt_path=<run>/checkpoints/best.ckpt pairs=datasets/nordland_pairs/test.csv
defaults:
  - /loss@model.loss: multi_similarity
  - override /task: siamese
  - override /model: siamese_yolov5
  - override /data: places_synthetic
  - _self_

seed: 0
tags: [synthetic, cpu, metric_learning, multi_similarity]

data:
  data_dir: ${paths.data_dir}/pairs_small
  image_size: [32, 64]
  places_per_batch: 32
  views_per_place: 2
  num_workers: 0

model:
  # YOLOv5n's CSPDarknet (1.3 M parameters): 2.5x cheaper per image than "s" at 32x64, so
  # 2.5x more steps fit the CPU budget; a 256-d embedding.
  yolo_scale: n
  embedding_dim: 256
  # Unit-length embeddings: the threshold lives on [0, 2] (multi-similarity works on their cosines).
  distance: l2_euclidean
  # AdamW learns much faster than SGD from scratch in a short run (docs/siamese.md).
  optimizer: adamw
  lr: 0.001
  weight_decay: 0.0001
  bn_momentum: 0.1
  # The loss: configs/loss/multi_similarity.yaml (batch-hard triplet collapsed in short runs: docs/siamese.md).

trainer:
  max_epochs: 30
  num_sanity_val_steps: 0
