# @package _global_
# The five-minute tour: synthetic pairs -> Siamese YOLOv5 -> test -> ONNX -> runtime loop queries.
#   vloc-train experiment=quickstart
# Renders datasets/pairs_small (and a short flight) on first use. Small images and few epochs
# keep it within ~10 minutes on 2 CPU cores; siamese_yolov5 is the paper-faithful version.
defaults:
  - override /task: siamese
  - override /model: siamese_yolov5
  - override /data: pairs

experiment_name: quickstart
seed: 0
tags: [quickstart]

data:
  data_dir: ${paths.data_dir}/pairs_small
  image_size: 96
  batch_size: 16
  eval_batch_size: 64
  cache_images: true

model:
  lr: 0.05
  scheduler: cosine

trainer:
  max_epochs: 6
  num_sanity_val_steps: 0

export_onnx: true
after_run:
  _target_: vloc_train.run.quickstart.loop_demo
  flight_dir: ${paths.data_dir}/flight_small
  seed: 0
  size: small
