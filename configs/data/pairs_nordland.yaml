# Nordland summer/winter pairs (real data, ../shared/data/nordland_tiny_64x32), converted with
#   python scripts/eval_nordland.py make-pairs --out datasets/nordland_pairs
# Places are split by track position: train.csv/val.csv from the first part, test.csv from the rest.
defaults:
  - pairs
  - _self_
data_dir: ${paths.data_dir}/nordland_pairs
generate_if_missing: false
image_size: [32, 64]
batch_size: 32
cache_images: true
