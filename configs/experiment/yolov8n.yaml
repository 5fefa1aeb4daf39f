# @package _global_
# Seed 002, Table 6 row "YOLOv8n", with the paper's training settings (Table 3):
# SGD, 300 epochs, batch 8, 8 workers, seed 100, weight decay 5e-4, momentum 0.937 (warmup 0.8),
# lr0 0.01, lrf 0.01, 3 warmup epochs, warmup bias lr 0.1, Wise-IoU alpha 1.9 delta 3; imgsz 640.
#   vloc-train experiment=yolov8n [trainer=gpu]
#   vloc-train -m experiment=yolov8n,wiou_v8n,gdetect_v8n,trim_v8n,lightv8n     (the whole ablation)
defaults:
  - override /task: detect
  - override /model: yolov8n
  - override /data: markers
  - override /callbacks: [default, ema]

seed: 100
tags: [seed002, table6, "YOLOv8n"]

data:
  imgsz: 640
  batch_size: 8
  num_workers: 8
  close_mosaic: 10
  generate_size: paper
  dataset_yaml: ${paths.data_dir}/markers_paper/dataset.yaml

model:
  lr0: 0.01
  lrf: 0.01
  momentum: 0.937
  weight_decay: 0.0005
  warmup_epochs: 3.0
  warmup_momentum: 0.8
  warmup_bias_lr: 0.1
  wiou_alpha: 1.9
  wiou_delta: 3.0

# ultralytics' EMA: decay 0.9999 ramped in over ~2000 updates
callbacks:
  ema:
    decay: 0.9999
    warmup_steps: 2000

trainer:
  max_epochs: 300
