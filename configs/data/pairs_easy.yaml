# The easy synthetic pairs of earlier versions (preset pairs_easy, docs/synthetic_world.md): positives
# within 1 m and 12 degrees under another time of day, no seasons, weather or shadows. Raw pixels
# already reach ROC AUC 0.985 on its test split, so it checks that training works, not that a
# network generalises; data=pairs is the hard default. Rendered into datasets/pairs_easy_small.
#   vloc-data generate pairs_easy --out datasets/pairs_easy_small
defaults:
  - pairs
  - _self_
preset: pairs_easy
data_dir: ${paths.data_dir}/pairs_easy_small
