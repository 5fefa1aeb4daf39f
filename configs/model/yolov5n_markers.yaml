# YOLOv5n (v6.0) as a marker detector (seed 002 Table 4 baseline; 1,872,157 params at nc 80, 4.5 GFLOPs) in the
# detection family: same data, metrics, export and runtime as YOLOv8n; YOLOv5 loss (box CIoU 0.05, obj 1.0, cls 0.5).
# (model=yolov5n is the same network in the segmentation module, for seed 003's tables.)
# Everything not set here (optimiser, thresholds, export) is as model=yolov8n.
defaults:
  - yolov8n
  - _self_
architecture: yolov5
network:
  _target_: vloc_train.models.detectors.yolov5_network
scale: n
# anchor-based heads: giou | ciou; gains as YOLOv5's / YOLOv7's hyp (dfl_gain and reg_max do not apply)
box_loss: ciou
box_gain: 0.05
obj_gain: 1.0
cls_gain: 0.5
