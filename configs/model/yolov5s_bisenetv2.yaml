# YOLOv5s + BiSeNetV2-style bilateral head (seed 003 Table II): detail branch on the image
# (64, 64, 128 channels, stride 8), semantic branch = P5 + context embedding, guided aggregation (128).
defaults:
  - yolov5s_psp
  - _self_
head: bisenetv2
aux_weight: 0.0
