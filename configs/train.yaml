# vloc-train: train one run (and test it on its best checkpoint).
#   vloc-train experiment=siamese_yolov5 [trainer=gpu] [debug=fdr] [k=v ...]
#   vloc-train -m experiment=siamese_yolov5,siamese_resnet      (one job per experiment)
# Order matters: later entries override earlier ones; the experiment overrides everything.
defaults:
  - _self_
  - task: siamese
  - model: null
  - data: null
  - callbacks: default
  - logger: default
  - trainer: cpu
  - paths: default
  - hydra: default
  - experiment: null
  - hparams_search: null
  - debug: null

# The run's name in outputs/<task>/<experiment>/...; the experiment file's name by default.
experiment_name: ${vloc_choice:experiment,default}
seed: 0
train: true
# Test on the best checkpoint after fitting (val metrics are recomputed on it too).
test: true
# Export the best checkpoint to ONNX (export.yaml's settings) at the end of the run.
export_onnx: false
# Resume: path to <run>/checkpoints/last.ckpt; the run continues in its own directory.
ckpt_path: null
# Optional tags stored in metrics.json (e.g. the paper row this run reproduces).
tags: []
