# @package _global_
# YOLOv5s + PSPNet, segmentation only, on real CamVid (11 classes, void ignored), sized for a 2-core CPU.
# The shared sample is CamVid's 101-image val split; convert it first (train on part, test on the rest):
#   vloc-data convert camvid ../shared/data/camvid_segnet_val --out datasets/camvid --test-fraction 0.3 --val-fraction 0.2   (50 train / 20 val / 31 test)
#   vloc-train experiment=yolov5s_psp_camvid_cpu
defaults:
  - override /task: segment
  - override /model: yolov5s_psp
  - override /data: camvid

seed: 0
tags: [seed003, camvid, cpu]

data:
  image_size: [128, 160]
  batch_size: 8

model:
  seg_classes: 11
  det_classes: 0
  optimizer: adamw
  lr: 0.002
  momentum: 0.9
  warmup_epochs: 1
  bn_momentum: 0.1

trainer:
  max_epochs: 30
  num_sanity_val_steps: 0
