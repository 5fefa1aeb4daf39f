# vloc-bench: cost of untrained models built from configs/model/<name>.yaml.
#   vloc-bench model=siamese_yolov5
#   vloc-bench bench.models=[siamese_yolov5,siamese_resnet] bench.imgsz=[224]
# Reports params, fp32 size (MB), GFLOPs (fused), latency pre / infer / post (ms) for torch
# and onnxruntime, and FPS = 1000 / (pre + infer + post), into bench.json and bench.md.
defaults:
  - model: null
  - paths: default
  - hydra: default
  - _self_

experiment_name: bench
seed: 0
bench:
  # Models to compare (config names in configs/model/); default: the model=... choice.
  models: []
  # Square input sizes in pixels; null = each model's own export size.
  imgsz: null
  warmup: 3
  repeats: 20
  batch_size: 1
  threads: 1
  opset: 17
  # Where bench.json and bench.md go; default: this run's Hydra directory.
  out: null

hydra:
  run:
    dir: ${paths.log_dir}/bench/${now:%Y-%m-%d_%H-%M-%S}
