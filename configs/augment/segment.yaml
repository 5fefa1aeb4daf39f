# Segmentation: random scale-crop, flips and colour jitter; masks and depth use nearest
# interpolation so every output value is one of the input's class ids (or ignore_index).
_target_: vloc_train.data.augment.SegmentAugment
size: [256, 256]
crop_scale: [0.25, 1.0]
crop_ratio: [0.75, 1.333]
fliplr: 0.5
flipud: 0.5
jitter_p: 0.8
brightness: 0.3
contrast: 0.3
saturation: 0.3
hue: 0.02
box_min_visibility: 0.35  # multi-task sets: boxes follow the crop and flips
seed: null
