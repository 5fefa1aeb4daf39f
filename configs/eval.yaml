# vloc-eval: evaluate a checkpoint on its validation and test splits.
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

hydra:
  run:
    dir: ${paths.log_dir}/eval/${now:%Y-%m-%d_%H-%M-%S}
