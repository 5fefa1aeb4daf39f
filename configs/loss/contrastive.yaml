# The paper's contrastive loss (Hadsell et al. 2006): vloc_train.losses.contrastive. On a pairs
# batch it scores each pair (the Table I rows); on a place batch every pair of the batch, the
# positive and the negative pairs averaged separately. Without a margin here, the model's `margin`.
# Use in an experiment: defaults: [- /loss@model.loss: contrastive]
name: contrastive
