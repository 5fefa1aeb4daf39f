# Multi-similarity loss (Wang et al. 2019) on cosine similarities, with the paper's pair mining
# (epsilon) and its defaults alpha 2, beta 50, base (lambda) 0.5. vloc_train.losses.metric_learning.
# Use in an experiment: defaults: [- /loss@model.loss: multi_similarity]
name: multi_similarity
alpha: 2.0
beta: 50.0
base: 0.5
epsilon: 0.1
