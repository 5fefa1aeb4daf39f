# @package _global_
# Seed 003 Table II row yolov5s_deeplabv3p sized for a 2-core CPU: synthetic segmentation set (small,
# 120 images 320x240) at 128x160, AdamW, 40 epochs, faster BatchNorm statistics.
# The head keeps the paper's widths here too (ASPP and decoder 256): 4.45 GFLOPs per 128x160 forward.
#   vloc-train experiment=yolov5s_deeplabv3p_cpu
defaults:
  - override /task: segment
  - override /model: yolov5s_deeplabv3p
  - override /data: segmentation

seed: 0
tags: [seed003, table2, yolov5s_deeplabv3p, cpu]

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
