# @package _global_
# Seed 003 Table II row yolov5s_psp sized for a 2-core CPU: synthetic segmentation set (small,
# 120 images 320x240) at 128x160, AdamW, 40 epochs, faster BatchNorm statistics.
# The head keeps the paper's widths here too (3x3 conv 512 after the pyramid): 1.55 GFLOPs per 128x160 forward
# against 0.98 with the earlier 128-wide head (docs/segmentation.md, "The heads against their papers").
#   vloc-train experiment=yolov5s_psp_cpu
defaults:
  - override /task: segment
  - override /model: yolov5s_psp
  - override /data: segmentation

seed: 0
tags: [seed003, table2, yolov5s_psp, cpu]

data:
  data_dir: ${paths.data_dir}/segmentation_small
  generate_size: small
  image_size: [128, 160]
  batch_size: 8

model:
  optimizer: adamw
  lr: 0.003
  momentum: 0.9
  weight_decay: 0.0005
  warmup_epochs: 1
  bn_momentum: 0.1

trainer:
  max_epochs: 40
  num_sanity_val_steps: 0
