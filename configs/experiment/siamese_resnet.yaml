# @package _global_
# Seed 000, Table I row "Siamese ResNet (ResNet-50, the paper's 98 MB model)": contrastive loss, SGD lr 0.1, 11 pairs per batch,
# 95 epochs, not pretrained, 224x224 inputs, random crop + Gaussian blur, 9000 pairs 80/20
# (the synthetic "pairs" preset at paper size: 7200 train / 1800 val, plus 1800 test pairs).
#   vloc-train experiment=siamese_resnet [trainer=gpu]
#   vloc-train -m experiment=siamese_yolov5,siamese_resnet,siamese_alexnet,siamese_googlenet   (Table I)
defaults:
  - override /task: siamese
  - override /model: siamese_resnet
  - override /data: pairs

seed: 0
tags: [seed000, table1, siamese_resnet]

data:
  data_dir: ${paths.data_dir}/pairs_paper
  generate_size: paper
  image_size: 224
  batch_size: 11
  num_workers: 4

model:
  lr: 0.1
  embedding_dim: 1000
  distance: euclidean

trainer:
  max_epochs: 95
