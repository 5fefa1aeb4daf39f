# Plain YOLOv5n detector (depth 0.33, width 0.25; seed 002 Table 4 baseline).
defaults:
  - yolov5s
  - _self_
scale: n
