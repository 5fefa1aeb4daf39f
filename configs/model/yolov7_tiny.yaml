# YOLOv7-tiny (seed 002 Table 4 baseline; deploy graph: 6,219,709 params at nc 80, 13.8 GFLOPs), ELAN-tiny +
# SPPCSPC-tiny, LeakyReLU(0.1), anchor-based head (3 anchors per level) trained with the YOLOv5 loss
# (box CIoU 0.05, obj 1.0, cls 0.5; YOLOv7's OTA assignment is not used).
# Everything not set here (optimiser, thresholds, export) is as model=yolov8n.
defaults:
  - yolov8n
  - _self_
architecture: yolov7_tiny
network:
  _target_: vloc_train.models.detectors.yolov7_tiny_network
scale: tiny
# anchor-based heads: giou | ciou; gains as YOLOv5's / YOLOv7's hyp (dfl_gain and reg_max do not apply)
box_loss: ciou
box_gain: 0.05
obj_gain: 1.0
cls_gain: 0.5
