# @package _global_
# siamese_nordland_ms_cpu trained twice as long (48 epochs, the cosine schedule stretched to them): about
# 15 CPU minutes. Validation ROC AUC still rises at the end of the 24-epoch run (docs/siamese.md).
#   vloc-train experiment=siamese_nordland_ms_long_cpu
#   vloc-eval ckpt_path=<run>/checkpoints/best.ckpt pairs=datasets/nordland_pairs/test.csv
defaults:
  - siamese_nordland_ms_cpu
  - _self_

experiment_name: siamese_nordland_ms_long_cpu

trainer:
  max_epochs: 48
