# @package _global_
# Siamese YOLOv5 trained on part of Nordland (summer vs winter, real data) and tested on the rest.
# Make the pairs first (consecutive stretches of the track: train 70%, val 10%, test the last 20%):
#   vloc-data convert nordland ../shared/data/nordland_tiny_64x32 --out datasets/nordland_pairs --split 0.7,0.1,0.2 --sequential
#   vloc-train experiment=siamese_nordland_cpu
defaults:
  - override /task: siamese
  - override /model: siamese_yolov5
  - override /data: pairs_nordland

seed: 0
tags: [seed000, nordland, real, cpu]

data:
  # Nordland frames are 64x32 (w x h), used at their own size (the stride-32 map is 1x2).
  image_size: [32, 64]
  batch_size: 32
  num_workers: 0
  # The first 1200 training pairs (600 places) keep an epoch to a few CPU minutes; null = all 5000.
  max_pairs: 1200

model:
  lr: 0.003
  momentum: 0.9
  margin: 5.0
  bn_momentum: 0.1

trainer:
  max_epochs: 2
  num_sanity_val_steps: 0
