# YOLOv5s + PSPNet segmentation head (seed 003, Table II's best row), multi-task by default:
# Detect head on P3/P4/P5 + PSPNet (Zhao et al. 2017) on P3 (stride 8, 128 channels for yolov5s):
# pyramid pooling bins 1, 2, 3, 6 (each pool -> 1x1 conv BN ReLU to 32 channels -> bilinear up),
# concat -> 3x3 conv 512 wide (the paper's) -> dropout 0.1 -> 1x1; auxiliary head (3x3 conv 64,
# a quarter of its input as PSPNet's 1024 -> 256) on the stride-16 stage, loss weight 0.4, training only.
# Where it differs from the paper: the features are YOLOv5s's P3, not a dilated ResNet's 2048-channel
# stride-8 map, so the pyramid branches are 32 wide (1/4 of the input, the paper's ratio) instead of 512.
# Set det_classes: 0 for segmentation only.
_target_: vloc_train.lit.segment.SegmentationModule
# Class counts of the synthetic segmentation set (12 pixel classes, 5 box classes); checked
# against the dataset at setup. null = take them from the dataset (then vloc-bench cannot build it).
seg_classes: 12
det_classes: 5
class_names: null
box_names: null
palette: null
ignore_index: 255
scale: s
# psp | deeplabv3p | bisenetv2
head: psp
# width of the head's main layer: PSPNet's 3x3 conv after the pyramid (512 in the paper)
head_channels: 512
# weight of each training-only head's cross-entropy (PSPNet's auxiliary head: 0.4); 0 builds none
aux_weight: 0.4
output_stride: 16
# Multi-task loss = seg_weight * CE(+aux) + det_weight * YOLOv5 detection loss.
seg_weight: 1.0
det_weight: 1.0
# giou (seed 003) | ciou
box_loss: giou
# YOLOv5's scratch recipe: SGD lr 0.01, momentum 0.937, weight decay 5e-4, warmup, cosine.
optimizer: sgd
lr: 0.01
momentum: 0.937
weight_decay: 0.0005
warmup_epochs: 3
min_lr_ratio: 0.01
# Must match the datamodule's image size.
input_size: ${oc.select:data.image_size,[256,256]}
conf_threshold: 0.25
iou_threshold: 0.45
# soft (Gaussian, seed 003) | standard
nms: soft
soft_nms_sigma: 0.5
# logits | class_ids: the ONNX segmentation output
export_seg_output: logits
# null keeps YOLO's BatchNorm momentum (0.03)
bn_momentum: null
