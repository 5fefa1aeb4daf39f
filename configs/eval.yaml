# vloc-eval: evaluate a checkpoint on its validation and test splits, or on files (pairs=, queries=).
#   vloc-eval ckpt_path=outputs/siamese/siamese_yolov5/<time>/checkpoints/best.ckpt [data=...]
# The model (and, unless data=... is given, the data) come from the checkpoint itself.
defaults:
  - task: null
  - model: null
  - data: null
  - trainer: cpu
  - paths: default
  - hydra: default
  - _self_
  - experiment: null
  - debug: null

experiment_name: eval
seed: 0
ckpt_path: ???
# Stages to evaluate, in order; val first so thresholds chosen on validation apply to test.
stages: [val, test]
# Output directory for metrics.json and plots/; default: this eval's Hydra run directory.
out: null

# Score files directly instead of the data splits (Siamese checkpoints; no train/val/test files needed):
#   vloc-eval ckpt_path=P pairs=datasets/nordland_pairs/test.csv
#   vloc-eval ckpt_path=P queries=DIR/query references=DIR/ref ground_truth=DIR/ground_truth_new.npy
# ground_truth: a CSV query,reference (file names, one row per true match) or VPR-Bench's ground_truth_new.npy.
# The pair metrics use the checkpoint's own threshold (pairs/...) and the best one on these pairs
# (pairs_best/..., optimistic); the baselines below are scored in the same run (baselines.<name>).
pairs: null
queries: null
references: null
ground_truth: null
files:
  batch_size: 64
  baselines: [raw_pixels, hog, orb_ransac]
  # [height, width] of the grey raw-pixel thumbnail and of the HOG window (multiples of 8).
  raw_size: [24, 32]
  hog_size: [48, 64]
  orb_features: 500
  # ORB + RANSAC matches image against image: retrieval with it is skipped above this many matchings.
  orb_max_matchings: 20000
  ks: [1, 5, 10]
  # Rows of plots/worst_mistakes.png.
  worst: 12

hydra:
  run:
    dir: ${paths.log_dir}/eval/${now:%Y-%m-%d_%H-%M-%S}
