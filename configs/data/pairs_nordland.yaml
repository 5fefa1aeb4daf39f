# Nordland summer/winter pairs (real data, ../shared/data/nordland_tiny_64x32), converted with
#   vloc-data convert nordland ../shared/data/nordland_tiny_64x32 --out datasets/nordland_pairs --split 0.7,0.1,0.2 --sequential
# Places are split by track position (--sequential): train.csv the first 70 %, val.csv the next 10 %,
# test.csv the last 20 %.
defaults:
  - pairs
  - _self_
data_dir: ${paths.data_dir}/nordland_pairs
generate_if_missing: false
image_size: [32, 64]
batch_size: 32
cache_images: true
