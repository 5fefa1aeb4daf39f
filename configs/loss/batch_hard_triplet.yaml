# Batch-hard triplet loss (Hermans et al. 2017): per anchor, its farthest positive and nearest
# negative in the batch, max(0, d_ap - d_an + margin). vloc_train.losses.metric_learning.
# The margin is in the model's distance: with distance l2_euclidean (unit vectors) 0.1-0.3.
# soft: true uses log(1 + exp(d_ap - d_an)) instead (no margin).
# Use in an experiment: defaults: [- /loss@model.loss: batch_hard_triplet]
name: batch_hard_triplet
margin: 0.2
soft: false
