# GDetect (seed 002 Table 6): YOLOv8n with GhostConv in place of every 3x3 head convolution.
# Every variant is these three choices: head (detect | gdetect), structure (full | trim), box_loss.
_target_: vloc_train.lit.detect.DetectionModule
# model.network is a spec DetectionModule builds itself (with num_classes and the options below),
# so Hydra passes it through instead of building it first.
_recursive_: false
# The family (ONNX metadata) and its network's constructor; a new architecture is a config like
# this one with its own name and constructor (docs/detection.md, "Adding an architecture").
architecture: yolov8
network:
  _target_: vloc_train.models.detectors.yolov8_network
num_classes: 13
# null: taken from the dataset YAML at setup (and stored in checkpoints / ONNX metadata)
class_names: null
scale: n
head: gdetect
structure: full
# trim only: heads on the layer-15/12 features (12_15, the paper's text) or on the PAN outputs 15/18 (15_18)
trim_heads: "12_15"
reg_max: 16
imgsz: ${oc.select:data.imgsz,640}
# ciou | giou | diou | iou | wiou_v1 | wiou_v2 | wiou_v3
box_loss: ciou
wiou_alpha: 1.9
wiou_delta: 3.0
# null: the Wise-IoU paper's 1 - 0.05^(1 / (batches per epoch x epochs))
wiou_momentum: null
box_gain: 7.5
cls_gain: 0.5
dfl_gain: 1.5
# sgd (Nesterov; seed 002 / ultralytics defaults) | adamw (beta1 = momentum)
optimizer: sgd
lr0: 0.01
lrf: 0.01
momentum: 0.937
weight_decay: 0.0005
warmup_epochs: 3.0
warmup_momentum: 0.8
warmup_bias_lr: 0.1
gradient_clip_norm: 10.0
# validation scores every box above 0.001 (COCO practice); deployment uses conf_threshold
val_conf_threshold: 0.001
conf_threshold: 0.25
iou_threshold: 0.7
max_detections: 300
soft_nms: false
soft_nms_sigma: 0.5
# NHWC memory layout: faster convolutions on CPU (oneDNN) and GPU (AMP)
channels_last: true
# The training forward through torch.compile (inductor). On the 2-core CPU it measured 0.79x eager's images/s,
# after minutes of compiling, and is not bit-reproducible: docs/training_speed.md, "Compiled training forward".
compile_training: false
