# @package _global_
# Detection-only YOLOv5n (v6.0; no segmentation head) on the synthetic segmentation set's
# object boxes (car, person, bench, animal, tree). Seed 003 Table I / seed 002 Table 4 baseline. GPU:
#   vloc-train experiment=yolov5n trainer=gpu
defaults:
  - override /task: segment
  - override /model: yolov5n
  - override /data: segmentation

seed: 0
tags: [yolov5n, detection]

task:
  monitor: val/map50_95

data:
  data_dir: ${paths.data_dir}/segmentation_paper
  generate_size: paper
  image_size: [480, 640]
  batch_size: 16
  with_masks: false

trainer:
  max_epochs: 100
