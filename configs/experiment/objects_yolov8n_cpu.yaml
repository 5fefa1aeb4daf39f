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
  close_mosaic: 6
  # 20 % of the samples in a changed visit's look (DetectAugment step 3b). Chosen on val (docs/object_loops.md):
  # 32 epochs with lighting 0.2 reach val mAP50 0.673 against 0.324 for 16 epochs without it (849 s CPU, within
  # the ~15 CPU-minute budget); 16 epochs with lighting 0.4 and both flips gave 0.285.
  lighting: 0.2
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
  max_epochs: 32
  num_sanity_val_steps: 0
