# @package _global_
# siamese_nordland_ms_cpu (multi-similarity) trained on a mix of Nordland's training places (75 % of the drawn
# places) and the synthetic pairs set's (25 %); validated and tested on Nordland (held-out places).
#   vloc-data convert nordland ../shared/data/nordland_tiny_64x32 --out datasets/nordland_pairs --split 0.7,0.1,0.2 --sequential
#   vloc-train experiment=siamese_mixed_cpu
defaults:
  - siamese_nordland_ms_cpu
  - override /data: places_mixed
  - _self_

tags: [nordland, synthetic, real, cpu, metric_learning, mixed]

data:
  # One epoch = as many batches as a pass over Nordland's 2500 training places.
  batches_per_epoch: 78

# The measured run (docs/siamese.md) used 12 epochs.
trainer:
  max_epochs: 12
