# Nordland's training places mixed with the synthetic pairs set's (a synthetic place = a positive
# pair's two views; an image seen only in negative pairs is a place of its own). Validation and
# test are Nordland's. source_weights: each set's share of the drawn places (Nordland first).
#   vloc-data convert nordland ../shared/data/nordland_tiny_64x32 --out datasets/nordland_pairs --split 0.7,0.1,0.2 --sequential
#   vloc-data generate pairs --out datasets/pairs_small      (or any vloc-train run on data=pairs)
defaults:
  - places_nordland
  - _self_
extra_train:
  - data_dir: ${paths.data_dir}/pairs_small
source_weights: [0.75, 0.25]
