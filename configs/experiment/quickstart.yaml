# @package _global_
# The five-minute tour: synthetic pairs -> Siamese YOLOv5 -> test -> ONNX -> runtime loop queries.
#   vloc-train experiment=quickstart
# Renders datasets/pairs_easy_small (the easy preset: it checks that training works in minutes; data=pairs
# is the hard default world, docs/synthetic_world.md) and a short flight on first use. Small images and few epochs
# keep it within ~10 minutes on 2 CPU cores; siamese_yolov5 is the paper-faithful version.
defaults:
  - override /task: siamese
  - override /model: siamese_yolov5
  - override /data: pairs_easy

experiment_name: quickstart
seed: 0
tags: [quickstart]

# Training knobs measured by the Siamese engineer (docs/siamese.md): 64 px inputs, the paper's
# 11 pairs per batch, SGD with momentum at lr 0.003, contrastive margin 5 (margin 1 lets the
# 1000-d sigmoid embeddings collapse), fast BatchNorm statistics for a short run.
data:
  data_dir: ${paths.data_dir}/pairs_easy_small
  image_size: 64
  batch_size: 11
  eval_batch_size: 64
  cache_images: true

model:
  lr: 0.003
  momentum: 0.9
  margin: 5.0
  bn_momentum: 0.1
  scheduler: cosine

trainer:
  max_epochs: 5
  num_sanity_val_steps: 0

export_onnx: true
after_run:
  _target_: vloc_train.run.quickstart.loop_demo
  flight_dir: ${paths.data_dir}/flight_small
  # The 24 m loop of seed 000: its localization pass queried against its learning pass.
  trajectory: loop
  seed: 0
  size: small
