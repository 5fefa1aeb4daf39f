# YOLOv5s + DeepLabV3+ head (seed 003 Table II): ASPP on P4 (output stride 16: dilations 6, 12, 18;
# output_stride 8 uses P3 with 12, 24, 36) + the stride-4 stage reduced to 48 channels.
defaults:
  - yolov5s_psp
  - _self_
head: deeplabv3p
aux_weight: 0.0
output_stride: 16
