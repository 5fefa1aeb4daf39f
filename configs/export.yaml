# vloc-export: write the network of a checkpoint to ONNX and verify it with onnxruntime.
#   vloc-export ckpt_path=outputs/.../checkpoints/best.ckpt [export.out=model.onnx] [export.opset=17]
#   vloc-export ckpt_path=... export.imgsz=[256,320]    # rectangular input for a 4:3 camera (480x640 frames)
defaults:
  - paths: default
  - hydra: default
  - _self_

experiment_name: export
seed: 0
ckpt_path: ???
export:
  # Output file; default: <run>/<experiment>.onnx next to the checkpoint's run directory.
  out: null
  opset: 17
  # Network input size: one int (square) or [height, width], each a multiple of the model's
  # largest stride (32 for YOLOv8n, 16 for the trimmed Lightv8n); null: the training imgsz, square.
  imgsz: null
  # Random inputs compared between PyTorch and onnxruntime after export.
  verify_batches: 3
  verify_batch_size: 2
  # Largest acceptable |torch - onnxruntime| on any output, as a fraction of max(1, that output's
  # largest magnitude) (boxes in pixels and logits round more coarsely in float32 than scores).
  tolerance: 1.0e-4

hydra:
  run:
    dir: ${paths.log_dir}/export/${now:%Y-%m-%d_%H-%M-%S}
