# @package _global_
# "Siamese GoogLeNet" sized for a 2-core CPU: the small synthetic pair set, 64x64 inputs, few epochs.
# Same network, loss and optimiser as siamese_googlenet; use it to check the pipeline, not the paper's numbers.
#   vloc-train experiment=siamese_googlenet_cpu
defaults:
  - siamese_googlenet
  - _self_

tags: [seed000, table1, siamese_googlenet, cpu]

data:
  data_dir: ${paths.data_dir}/pairs_small
  generate_size: small
  image_size: 64
  num_workers: 0
  cache_images: true

# Measured for short CPU runs (docs/siamese.md): SGD with momentum at a small lr, fast BN statistics.
model:
  lr: 0.003
  momentum: 0.9
  bn_momentum: 0.1

trainer:
  max_epochs: 8
  num_sanity_val_steps: 0
