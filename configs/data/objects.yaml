# The synthetic object-loop set (seed 001): YOLO boxes of 18 classes (14 static, 4 dynamic; configs/library/synth_objects.yaml),
# places split 7:1:2 into images/{train,val,test}. Rendered into datasets/objects_small on first use
# (vloc-data generate objects --out ...). Layout and loop truth: docs/object_loops.md.
defaults:
  - /augment@_global_.augment: detect
  - _self_
_target_: vloc_train.data.detection_datamodule.DetectionDataModule
dataset_yaml: ${paths.data_dir}/objects_small/dataset.yaml
imgsz: 640
batch_size: 8
eval_batch_size: 16
num_workers: 2
# Raise the loader workers' nice value by this much: with as many cores as torch threads, niced workers run
# in the step's single-threaded gaps instead of taking a core from the training threads (docs/training_speed.md).
worker_nice: 0
mosaic: ${augment.mosaic}
close_mosaic: 10
random_scale: ${augment.random_scale}
translate: ${augment.translate}
hsv_h: ${augment.hsv_h}
hsv_s: ${augment.hsv_s}
hsv_v: ${augment.hsv_v}
fliplr: ${augment.fliplr}
flipud: ${augment.flipud}
# Decoded, resized training images kept in RAM (on in the _cpu experiments): 3 x imgsz^2 x aspect bytes
# each, 48 MB for markers_small at 320; images past cache_max_bytes are decoded on use.
cache: false
cache_max_bytes: 4294967296
validate: true
max_images: null
seed: ${seed}
generate_if_missing: true
preset: objects
generate_seed: 0
generate_size: small
generated_dir: ${paths.data_dir}/${.preset}_${.generate_size}
