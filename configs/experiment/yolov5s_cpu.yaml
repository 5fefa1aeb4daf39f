# @package _global_
# Detection-only YOLOv5s sized for a 2-core CPU (synthetic segmentation set, small, 128x160).
#   vloc-train experiment=yolov5s_cpu
defaults:
  - override /task: segment
  - override /model: yolov5s
  - override /data: segmentation

seed: 0
tags: [yolov5s, detection, cpu]

task:
  monitor: val/map50_95

data:
  data_dir: ${paths.data_dir}/segmentation_small
  generate_size: small
  image_size: [128, 160]
  batch_size: 8
  with_masks: false

model:
  optimizer: adamw
  lr: 0.003
  momentum: 0.9
  warmup_epochs: 1
  bn_momentum: 0.1

trainer:
  max_epochs: 40
  num_sanity_val_steps: 0
