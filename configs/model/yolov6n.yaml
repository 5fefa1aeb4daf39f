# YOLOv6n v3.0 (seed 002 Table 4 baseline; EfficientRep + Rep-BiFPAN + efficient decoupled head, RepVGG blocks
# fused for deployment: 4.65M params deployed, 4.7M with the idle anchor-aided branches YOLOv6 counts, 11.4 GFLOPs).
# Anchor-free, direct ltrb distances (reg_max 0); task-aligned loss with YOLOv6's assigner (topk 13, alpha 1, beta 6)
# and loss weights (iou 2.5, class 1.0); GIoU box loss (YOLOv6n uses SIoU, which vloc does not have), BCE classes (not VFL).
# Everything not set here (optimiser, thresholds, export) is as model=yolov8n.
defaults:
  - yolov8n
  - _self_
architecture: yolov6
network:
  _target_: vloc_train.models.detectors.yolov6_network
scale: n
# direct distances (YOLOv6 v3.0 N); >= 2 predicts DFL bins instead (YOLOv6-M/L)
reg_max: 0
# ciou | giou | diou | iou | wiou_v1 | wiou_v2 | wiou_v3
box_loss: giou
box_gain: 2.5
cls_gain: 1.0
