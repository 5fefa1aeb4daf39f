# @package _global_
# siamese_nordland_ms_cpu trained four times as long (96 epochs, the cosine schedule stretched to them): about
# 33 CPU minutes per seed. Measured figures: docs/siamese.md, "The loop-closure table over 3 seeds".
#   vloc-train experiment=siamese_nordland_ms_xlong_cpu
#   vloc-eval ckpt_path=<run>/checkpoints/best.ckpt pairs=datasets/nordland_pairs/test.csv
defaults:
  - siamese_nordland_ms_cpu
  - _self_

experiment_name: siamese_nordland_ms_xlong_cpu

trainer:
  max_epochs: 96
