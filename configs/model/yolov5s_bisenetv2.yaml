# YOLOv5s + BiSeNetV2 head (seed 003 Table II; Yu et al. 2021), the paper's whole two-branch network on
# the image beside the YOLOv5s trunk (which then feeds the Detect head only; with det_classes: 0 no
# trunk is built):
#   detail branch S1-S3: 3x3 conv BN ReLU, 64, 64, 128 channels (2, 3, 3 layers), stride 8;
#   semantic branch: Stem block (16, stride 4) -> GE layers S3 (32), S4 (64), S5 (128; 1 + 3 layers),
#     expansion 6 -> Context Embedding (global average pool, BN, 1x1 conv, add, final 3x3 conv), stride 32;
#   bilateral guided aggregation, 128 channels -> segmentation head: 3x3 conv C_t -> dropout 0.1 -> 1x1;
#   booster heads (3x3 conv 128 -> dropout 0.1 -> 1x1) on the stem, S3, S4 and S5 (before CE), training
#     only, each cross-entropy weighted 1 as in the paper.
# Where it differs from the paper: plain cross-entropy instead of OHEM for every head. The paper makes the
# heads' width C_t a parameter; C_t = 1024 is the value of both public reproductions (mmsegmentation,
# CoinCheung/BiSeNet), booster width 128 that of CoinCheung/BiSeNet (one 3x3 conv per booster, as the paper's
# Fig. 7 draws it). With det_classes > 0 the head shares only the input image with the Detect head's trunk.
defaults:
  - yolov5s_psp
  - _self_
head: bisenetv2
# C_t, the segmentation head's 3x3 conv width
head_channels: 1024
# weight of each of the four booster heads' cross-entropy (1 in the paper); 0 builds no boosters
aux_weight: 1.0
