# YOLOv5s + DeepLabV3+ head (seed 003 Table II; Chen et al. 2018): ASPP on P4 (output stride 16: a 1x1
# branch, 3x3 at dilations 6, 12, 18, image pooling; output_stride 8 uses P3 with 12, 24, 36), 256
# wide, concat -> 1x1 -> dropout 0.5; decoder: the stride-4 stage reduced to 48 channels by a 1x1 conv,
# concat with the upsampled ASPP -> two 3x3 convs (256) -> 1x1. No auxiliary head (the paper has none).
# Where it differs from the paper: the high-level map is YOLOv5s's P4 (256 channels) instead of an
# Xception / ResNet stage; the low-level map is YOLOv5s's stride-4 stage (64 channels).
defaults:
  - yolov5s_psp
  - _self_
head: deeplabv3p
# ASPP and decoder width (256 in the paper)
head_channels: 256
aux_weight: 0.0
output_stride: 16
