# The synthetic UAVLD-like marker set (seed 002): YOLO pose labels, 13 marker classes, split 7:1:2.
# Rendered into datasets/markers_small on first use (vloc-data generate markers --out ...).
_target_: vloc_train.data.detection_datamodule.DetectionDataModule
dataset_yaml: ${paths.data_dir}/markers_small/dataset.yaml
imgsz: 640
batch_size: 8
eval_batch_size: 16
num_workers: 2
# ultralytics' augmentation defaults; mosaic switches off for the last close_mosaic epochs.
mosaic: 1.0
close_mosaic: 10
# random zoom range 1 +- random_scale (ultralytics: scale)
random_scale: 0.5
translate: 0.1
hsv_h: 0.015
hsv_s: 0.7
hsv_v: 0.4
# Markers are chiral: a mirrored marker is another pattern, so no horizontal flips by default.
fliplr: 0.0
flipud: 0.0
cache: false
validate: true
max_images: null
seed: ${seed}
generate_if_missing: true
preset: markers
generate_seed: 0
generate_size: small
