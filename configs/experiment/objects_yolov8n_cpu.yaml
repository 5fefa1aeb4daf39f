# @package _global_
# A detector for object-level loop closure (seed 001) sized for a 2-core CPU: YOLOv8n at imgsz 256 on the small
# synthetic objects set (18 classes), a fixed epoch budget (~15 CPU minutes, docs/object_loops.md has the
# measured time and mAP), the synthetic world's semantic library in the export's metadata.
#   vloc-train experiment=objects_yolov8n_cpu export_onnx=true
defaults:
  - /library@model.semantic_library: synth_objects
  - override /task: detect
  - override /model: yolov8n
  - override /data: objects
  - override /callbacks: [default, ema]

seed: 100
tags: [seed001, objects, "YOLOv8n", cpu]

data:
  # training images decoded once into RAM (48 MB at 320 for markers_small): no PNG decode per mosaic (docs/training_speed.md)
  cache: true
  imgsz: 256
  batch_size: 8
  # one loader process beside the training process keeps both cores busy (scripts/bench_train_throughput.py)
  num_workers: 1
  close_mosaic: 4
  # data.lighting=0.4 data.fliplr=0.5 data.flipud=0.5 (40 % of the samples in a changed visit's look, DetectAugment
  # step 3b, and both flips) was measured at these 16 epochs: val mAP50 0.285 against 0.324 without (test 0.318 vs
  # 0.391; changed-light recall up, noon recall down; docs/object_loops.md), so chosen on val: off.
  lighting: 0.0
  generate_size: small
  dataset_yaml: ${paths.data_dir}/objects_small/dataset.yaml

model:
  num_classes: 18
  warmup_epochs: 1.0

callbacks:
  ema:
    decay: 0.9999
    warmup_steps: 200

trainer:
  max_epochs: 16
  num_sanity_val_steps: 0
