# The synthetic objects world (seed 001) as place batches for a Siamese model used by object-level loop
# closure (`vloc-runtime loop --method siamese|fused`, scripts/object_loop_table.py). Make the pairs from the
# set's loop truth first (splits are the set's own: 70 / 10 / 20 places):
#   vloc-data generate objects --size small --out datasets/objects_small
#   vloc-data convert objects-pairs datasets/objects_small --out datasets/objects_pairs
# A place is a connected set of loop pairs: a place's visits (map, same light, changed light), joined with
# neighbouring places whose views overlap (objects_small's 70 training places make 32 such groups).
defaults:
  - places_synthetic
  - _self_
data_dir: ${paths.data_dir}/objects_pairs
generate_if_missing: false
# 640 x 480 frames at a fifth of their size, aspect kept (h, w).
image_size: [96, 128]
places_per_batch: 16
views_per_place: 3
