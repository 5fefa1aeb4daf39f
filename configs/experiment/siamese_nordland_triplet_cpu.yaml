# @package _global_
# Siamese YOLOv5n on Nordland's training places with batch-hard triplet mining and augmentation
# that imitates the changes between visits (configs/augment/place_recognition.yaml); from scratch,
# about 10 CPU minutes. Val = the next 10 % of the track, test = the last 20 % (held-out places).
#   vloc-data convert nordland ../shared/data/nordland_tiny_64x32 --out datasets/nordland_pairs --split 0.7,0.1,0.2 --sequential
#   vloc-train experiment=siamese_nordland_triplet_cpu
#   vloc-eval ckpt_path=<run>/checkpoints/best.ckpt pairs=datasets/nordland_pairs/test.csv
defaults:
  - /loss@model.loss: batch_hard_triplet
  - override /task: siamese
  - override /model: siamese_yolov5
  - override /data: places_nordland
  - _self_

seed: 0
tags: [nordland, real, cpu, metric_learning]

data:
  # Nordland frames are 64x32 (w x h), used at their own size.
  image_size: [32, 64]
  # 32 places x 2 views: each image has 1 positive and 62 negatives to mine from.
  places_per_batch: 32
  views_per_place: 2
  num_workers: 0
  max_pairs: null

model:
  # YOLOv5n's CSPDarknet (1.3 M parameters): 2.5x cheaper per image than "s" at 32x64, so
  # 2.5x more steps fit the CPU budget; a 256-d embedding.
  yolo_scale: n
  embedding_dim: 256
  # Unit-length embeddings: the triplet margin and the threshold live on [0, 2].
  distance: l2_euclidean
  # AdamW learns much faster than SGD from scratch in a short run (docs/siamese.md).
  optimizer: adamw
  lr: 0.001
  weight_decay: 0.0001
  bn_momentum: 0.1
  # The loss (configs/loss/batch_hard_triplet.yaml): margin 0.2; loss@model.loss=multi_similarity switches it.

trainer:
  max_epochs: 12
  num_sanity_val_steps: 0
