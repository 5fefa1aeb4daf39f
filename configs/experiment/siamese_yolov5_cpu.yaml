# @package _global_
# "Siamese YOLOv5" sized for a 2-core CPU: the small synthetic pair set, 96x96 inputs, few epochs.
# Same network, loss and optimiser as siamese_yolov5; use it to check the pipeline, not the paper's numbers.
#   vloc-train experiment=siamese_yolov5_cpu
defaults:
  - siamese_yolov5
  - _self_

tags: [seed000, table1, siamese_yolov5, cpu]

data:
  data_dir: ${paths.data_dir}/pairs_small
  generate_size: small
  image_size: 96
  num_workers: 0
  cache_images: true

trainer:
  max_epochs: 10
  num_sanity_val_steps: 0
