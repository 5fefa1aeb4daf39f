# YOLOv3 (seed 001's detector): Darknet-53 backbone (52 convolutions, residual blocks 1-2-8-8-4) and the
# three-scale FPN head (strides 8/16/32, COCO anchors); 61,949,149 params at nc 80 (published 61.9 M).
# Anchor-based, trained with the YOLOv5 loss (box CIoU 0.05, obj 1.0, cls 0.5), as model=yolov3_tiny.
# Everything not set here (optimiser, thresholds, export) is as model=yolov8n.
defaults:
  - yolov8n
  - _self_
architecture: yolov3
network:
  _target_: vloc_train.models.detectors.yolov3_network
scale: full
# anchor-based heads: giou | ciou; gains as YOLOv5's hyp (dfl_gain and reg_max do not apply)
box_loss: ciou
box_gain: 0.05
obj_gain: 1.0
cls_gain: 0.5
