# @package _global_
# "WIoU-v8n" (seed 002 Table 6) sized for a 2-core CPU: imgsz 320, 24 epochs (a fixed epoch budget, so
# the same seed gives the same metrics however loaded the machine) on the small synthetic marker set. Otherwise as experiment=wiou_v8n.
#   vloc-train experiment=wiou_v8n_cpu
#   vloc-train -m experiment=yolov8n_cpu,wiou_v8n_cpu,gdetect_v8n_cpu,trim_v8n_cpu,lightv8n_cpu
defaults:
  - wiou_v8n
  - _self_

tags: [seed002, table6, "WIoU-v8n", cpu]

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
