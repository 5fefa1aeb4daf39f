# The synthetic world's segmentation set (masks, depth, object boxes, poses); rendered into
# data_dir on first use. size small: 120 images 320x240; paper: 1000 images 640x480 (split 7:1:2).
# Only generated_dir (datasets/<preset>_<size>) is rendered into: a data_dir you name is never
# generated, a missing one is an error.
defaults:
  - /augment@_global_.augment: segment
  - _self_
_target_: vloc_train.data.segmentation_datamodule.SegmentationDataModule
data_dir: ${paths.data_dir}/segmentation_small
# [height, width], multiples of 32; images are stretched to it (as the runtime does).
image_size: [256, 320]
batch_size: 8
eval_batch_size: 16
num_workers: 0
# boxes for the multi-task / detection rows
with_boxes: true
with_masks: true
# Training augmentation (vloc_train.data.augment.SegmentAugment): the values live in
# configs/augment/segment.yaml (cfg.augment, loaded by the defaults above) and are passed here;
# data.augment=false turns it off.
augment:
  fliplr: ${augment.fliplr}
  flipud: ${augment.flipud}
  contrast: ${augment.contrast}
  brightness: ${augment.brightness}
cache_images: true
val_fraction: 0.2
test_fraction: 0.2
split_seed: 0
max_images: null
generate_if_missing: true
preset: segmentation
generate_seed: 0
generate_size: small
generated_dir: ${paths.data_dir}/${.preset}_${.generate_size}
validate: true
seed: ${seed}
