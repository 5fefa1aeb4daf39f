# @package _global_
# Seed 003 Table II: YOLOv5s + DeepLabV3+ head (paper: 68.3 mIoU), multi-task (detection + segmentation).
# Paper-scale run (GPU): the synthetic segmentation set at size paper (1000 images 640x480).
#   vloc-train experiment=yolov5s_deeplabv3p trainer=gpu
defaults:
  - override /task: segment
  - override /model: yolov5s_deeplabv3p
  - override /data: segmentation

seed: 0
tags: [seed003, table2, yolov5s_deeplabv3p]

data:
  data_dir: ${paths.data_dir}/segmentation_paper
  generate_size: paper
  image_size: [480, 640]
  batch_size: 16

trainer:
  max_epochs: 100
