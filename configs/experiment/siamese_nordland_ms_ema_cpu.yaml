# @package _global_
# siamese_nordland_ms_xlong_cpu (multi-similarity, 96 epochs, about 17 CPU minutes a seed here) validated,
# tested and exported on an exponential moving average of the weights (callbacks/ema.yaml).
# Nordland test ROC AUC 0.953 +- 0.003 over seeds 1-3 (R@1 0.273), the best recipe here; at 24 epochs (seed 0)
# the average did not move the test figure (0.934 against 0.933): docs/siamese.md, "EMA and a linear embedding".
#   vloc-data convert nordland ../shared/data/nordland_tiny_64x32 --out datasets/nordland_pairs --split 0.7,0.1,0.2 --sequential
#   vloc-train experiment=siamese_nordland_ms_ema_cpu
#   vloc-eval ckpt_path=<run>/checkpoints/best.ckpt pairs=datasets/nordland_pairs/test.csv
defaults:
  - siamese_nordland_ms_xlong_cpu
  - override /callbacks: [default, ema]
  - _self_

experiment_name: siamese_nordland_ms_ema_cpu
tags: [nordland, real, cpu, metric_learning, multi_similarity, ema]

callbacks:
  ema:
    # ~78 steps an epoch: an average over the last ~6 epochs (500 steps), as probed at 24 epochs.
    decay: 0.998
    warmup_steps: 100
