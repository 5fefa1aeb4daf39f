# Plain YOLOv5s detector (v6.0: CSPDarknet, PAN, anchor-based Detect), no segmentation head
# (seed 003 Table I row). Detection metrics: precision, recall, map50, map50_95.
defaults:
  - yolov5s_psp
  - _self_
seg_classes: 0
aux_weight: 0.0
