# @package _global_
# siamese_nordland_ms_cpu trained four times as long (96 epochs, the cosine schedule stretched to them): about
# 23 CPU minutes per seed (1393 s). Test ROC AUC 0.945 ± 0.003 over seeds 1-3 (docs/siamese.md, "96 epochs").
#   vloc-train experiment=siamese_nordland_ms_xlong_cpu
#   vloc-eval ckpt_path=<run>/checkpoints/best.ckpt pairs=datasets/nordland_pairs/test.csv
defaults:
  - siamese_nordland_ms_cpu
  - _self_

experiment_name: siamese_nordland_ms_xlong_cpu

trainer:
  max_epochs: 96
