# @package _global_
# Seed 001's detector for object-level loop closure: YOLOv3 (Darknet-53, three-scale head) on the synthetic
# objects set at imgsz 640, with the synthetic world's semantic library in the export's metadata (key
# semantic_library, read back by vloc-runtime loop --method objects). Paper-size: for GPUs.
#   vloc-train experiment=objects_yolov3 trainer=gpu
#   vloc-export ckpt_path=... ; vloc-runtime loop --method objects --model objects_yolov3.onnx --images ... --out DIR
defaults:
  - /library@model.semantic_library: synth_objects
  - override /task: detect
  - override /model: yolov3
  - override /data: objects
  - override /callbacks: [default, ema]

seed: 100
tags: [seed001, objects, "YOLOv3"]

data:
  imgsz: 640
  batch_size: 16
  num_workers: 8
  close_mosaic: 10
  generate_size: paper
  dataset_yaml: ${paths.data_dir}/objects_paper/dataset.yaml

model:
  num_classes: 18
  lr0: 0.01
  lrf: 0.01
  momentum: 0.937
  weight_decay: 0.0005
  warmup_epochs: 3.0
  warmup_momentum: 0.8
  warmup_bias_lr: 0.1

callbacks:
  ema:
    decay: 0.9999
    warmup_steps: 2000

trainer:
  max_epochs: 300
