# Reseeds every RNG at the start of each training epoch from (seed, epoch), so shuffling and
# augmentation of epoch k are the same whether or not the run was resumed before it.
epoch_seed:
  _target_: vloc_train.lit.callbacks.EpochSeed
  seed: ${seed}
