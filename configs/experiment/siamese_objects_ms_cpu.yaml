# @package _global_
# A Siamese YOLOv5n for the objects world (seed 001's object-level loop closure): the multi-similarity
# recipe of siamese_nordland_ms_cpu on the world's training places (configs/data/places_objects.yaml:
# 16 places x 3 visits per batch, the visits' own lighting changes plus the real-change augmentation).
# It is the Siamese half of the fused object loop: 176 s CPU, objects pairs test ROC AUC 0.918 (seed 0;
# docs/object_loops.md). siamese_objects_2worlds_ms_cpu adds a second world and does much better there.
#   vloc-data convert objects-pairs datasets/objects_small --out datasets/objects_pairs
#   vloc-train experiment=siamese_objects_ms_cpu
#   python scripts/object_loop_table.py --detector <detector>.onnx --siamese <run>/siamese_objects_ms_cpu.onnx
defaults:
  - /loss@model.loss: multi_similarity
  - override /task: siamese
  - override /model: siamese_yolov5
  - override /data: places_objects
  - _self_

seed: 0
tags: [seed001, objects, cpu, metric_learning, multi_similarity]
export_onnx: true

data:
  num_workers: 0

model:
  yolo_scale: n
  embedding_dim: 256
  distance: l2_euclidean
  optimizer: adamw
  lr: 0.001
  weight_decay: 0.0001
  bn_momentum: 0.1

trainer:
  # 70 training places join into 32 place groups (overlapping views of neighbouring places): 2 batches an epoch.
  max_epochs: 100
  num_sanity_val_steps: 0
