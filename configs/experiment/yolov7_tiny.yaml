# @package _global_
# Seed 002, Table 4 row "YOLOv7-tiny", with the paper's training settings (Table 3, the same for every row):
# SGD, 300 epochs, batch 8, 8 workers, seed 100, weight decay 5e-4, momentum 0.937 (warmup 0.8),
# lr0 0.01, lrf 0.01, 3 warmup epochs, warmup bias lr 0.1; imgsz 640; the markers set.
#   vloc-train experiment=yolov7_tiny [trainer=gpu]
#   vloc-train -m experiment=yolov3_tiny,yolov5n_markers,yolov6n,yolov7_tiny,yolov8n     (the whole table)
defaults:
  - override /task: detect
  - override /model: yolov7_tiny
  - override /data: markers
  - override /callbacks: [default, ema]

seed: 100
tags: [seed002, table4, "YOLOv7-tiny"]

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

# ultralytics' EMA: decay 0.9999 ramped in over ~2000 updates
callbacks:
  ema:
    decay: 0.9999
    warmup_steps: 2000

trainer:
  max_epochs: 300
