# CamVid (real, 11 classes, void -> ignore 255), after
#   vloc-data convert camvid ../shared/data/camvid_segnet_val --out datasets/camvid --test-fraction 0.3 --val-fraction 0.2
# (the shared sample is CamVid's 101-image val split: we train on part of it and test on the rest).
defaults:
  - segmentation
  - _self_
data_dir: ${paths.data_dir}/camvid
image_size: [352, 480]
with_boxes: false
generate_if_missing: false
