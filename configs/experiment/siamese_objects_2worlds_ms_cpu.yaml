# @package _global_
# siamese_objects_ms_cpu on the places of two objects worlds: the training split of world 0 (the set whose
# val and test splits score it) and every split of a second world rendered with another seed (its layout,
# places and objects are new). About 3.3x the training places (103 against 32 place groups) and
# 340-346 s CPU (seeds 0-2). Measured figures: docs/object_loops.md.
#   vloc-data generate objects --size small --seed 1 --out datasets/objects_small_seed1
#   vloc-data convert objects-pairs datasets/objects_small_seed1 --out datasets/objects_pairs_seed1
#   vloc-train experiment=siamese_objects_2worlds_ms_cpu
defaults:
  - siamese_objects_ms_cpu
  - _self_

experiment_name: siamese_objects_2worlds_ms_cpu

data:
  extra_train:
    - {data_dir: "${paths.data_dir}/objects_pairs_seed1", train_csv: train.csv}
    - {data_dir: "${paths.data_dir}/objects_pairs_seed1", train_csv: val.csv}
    - {data_dir: "${paths.data_dir}/objects_pairs_seed1", train_csv: test.csv}
