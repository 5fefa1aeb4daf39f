# YOLOv3-tiny (seed 002 Table 4 baseline; ultralytics/yolov3 layout: 8,849,182 params fused at nc 80, 13.2 GFLOPs),
# anchor-based head on P4/P5 (3 anchors each) trained with the YOLOv5 loss (box CIoU 0.05, obj 1.0, cls 0.5).
# Everything not set here (optimiser, thresholds, export) is as model=yolov8n.
defaults:
  - yolov8n
  - _self_
architecture: yolov3_tiny
network:
  _target_: vloc_train.models.detectors.yolov3_tiny_network
scale: tiny
# anchor-based heads: giou | ciou; gains as YOLOv5's / YOLOv7's hyp (dfl_gain and reg_max do not apply)
box_loss: ciou
box_gain: 0.05
obj_gain: 1.0
cls_gain: 0.5
