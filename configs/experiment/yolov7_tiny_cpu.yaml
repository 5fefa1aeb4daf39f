# @package _global_
# "YOLOv7-tiny" (seed 002 Table 4) sized for a 2-core CPU, as experiment=yolov8n_cpu: imgsz 320, 24 epochs
# (a fixed epoch budget, so the same seed gives the same metrics however loaded the machine) on the
# small synthetic marker set. Otherwise as experiment=yolov7_tiny.
#   vloc-train experiment=yolov7_tiny_cpu
#   vloc-train -m experiment=yolov3_tiny_cpu,yolov5n_markers_cpu,yolov6n_cpu,yolov7_tiny_cpu,yolov8n_cpu
defaults:
  - yolov7_tiny
  - _self_

tags: [seed002, table4, "YOLOv7-tiny", cpu]

data:
  # training images decoded once into RAM (48 MB at 320 for markers_small): no PNG decode per mosaic (docs/training_speed.md)
  cache: true
  imgsz: 320
  batch_size: 8
  # one loader process beside the training process keeps both cores busy (scripts/bench_train_throughput.py)
  num_workers: 1
  # mosaic off for the last 6 epochs: the test images are not mosaics
  close_mosaic: 6
  generate_size: small
  dataset_yaml: ${paths.data_dir}/markers_small/dataset.yaml

model:
  warmup_epochs: 1.0

callbacks:
  ema:
    decay: 0.9999
    warmup_steps: 200

trainer:
  max_epochs: 24
  num_sanity_val_steps: 0
