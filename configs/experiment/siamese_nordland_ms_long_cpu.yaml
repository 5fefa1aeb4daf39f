# @package _global_
# siamese_nordland_ms_cpu trained twice as long (48 epochs, the cosine schedule stretched to them): about
# 16.5 CPU minutes (990 s). Test ROC AUC 0.937 ± 0.011 over seeds 1-3 against 0.915 ± 0.006 at 24 epochs (docs/siamese.md).
#   vloc-train experiment=siamese_nordland_ms_long_cpu
#   vloc-eval ckpt_path=<run>/checkpoints/best.ckpt pairs=datasets/nordland_pairs/test.csv
defaults:
  - siamese_nordland_ms_cpu
  - _self_

experiment_name: siamese_nordland_ms_long_cpu

trainer:
  max_epochs: 48
