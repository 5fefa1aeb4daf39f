# Detection / marker keypoints: HSV + one random affine applied to image, boxes and keypoints
# alike. Mosaic is vloc_train.data.augment.mosaic, applied by the datamodule (mosaic_p there).
# Flips default to 0 because markers are chiral; set fliplr/flipud (and flip_idx for
# left/right keypoints) for object sets such as DOTA.
_target_: vloc_train.data.augment.DetectAugment
hue_shift: 3.0
sat_shift: 40.0
val_shift: 30.0
hsv_p: 0.8
degrees: 0.0
translate: 0.1
scale: 0.5
shear: 0.0
fliplr: 0.0
flipud: 0.0
flip_idx: null
min_visibility: 0.35
min_size: 2.0
fill: 114
blur_p: 0.0
seed: null
