# @package _global_
# "Siamese ResNet (ResNet-50, the paper's 98 MB model)" sized for a 2-core CPU: the small synthetic pair set, 96x96 inputs, few epochs.
# Same network, loss and optimiser as siamese_resnet; use it to check the pipeline, not the paper's numbers.
#   vloc-train experiment=siamese_resnet_cpu
defaults:
  - siamese_resnet
  - _self_

tags: [seed000, table1, siamese_resnet, cpu]

data:
  data_dir: ${paths.data_dir}/pairs_small
  generate_size: small
  image_size: 96
  num_workers: 0
  cache_images: true

trainer:
  max_epochs: 10
  num_sanity_val_steps: 0
