# Place-recognition pairs (seed 000: random crop + Gaussian blur), plus colour jitter.
# Each image of a pair gets its own draw. Build with vloc_train.data.augment.build_augment(cfg).
_target_: vloc_train.data.augment.PairAugment
size: [224, 224]
crop_scale: [0.7, 1.0]
crop_ratio: [0.9, 1.1]
blur_p: 0.5
blur_sigma: [0.1, 1.5]
jitter_p: 0.8
brightness: 0.3
contrast: 0.3
saturation: 0.3
hue: 0.03
seed: null
