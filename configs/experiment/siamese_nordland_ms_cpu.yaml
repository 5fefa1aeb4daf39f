# @package _global_
# siamese_nordland_triplet_cpu with the multi-similarity loss (Wang et al. 2019) instead of the
# batch-hard triplet: same data, augmentation, network and budget.
#   vloc-train experiment=siamese_nordland_ms_cpu
defaults:
  - siamese_nordland_triplet_cpu
  - override /loss@model.loss: multi_similarity
  - _self_

tags: [nordland, real, cpu, metric_learning, multi_similarity]

# 24 epochs: 440 s CPU on the shared 2-core machine (test ROC AUC 0.915; 12 epochs: 0.909, 323 s).
trainer:
  max_epochs: 24
