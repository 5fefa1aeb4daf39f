# Segmentation training augmentation: vloc_train.data.augment.SegmentAugment, what the
# segmentation datamodule runs on every training sample (drawn from (seed, epoch, index)):
# a horizontal flip with probability fliplr, a vertical one with flipud (masks and YOLO boxes
# follow; an aerial view has no preferred left/right or up/down), then image * gain + bias with
# gain uniform in `contrast` and bias uniform in `brightness` (grey levels), clipped to 0..255.
# configs/data/segmentation.yaml (and camvid.yaml through it) passes these values as data.augment,
# so editing this file or overriding augment.flipud=0.0 changes segmentation training.
_target_: vloc_train.data.augment.SegmentAugment
fliplr: 0.5
flipud: 0.5
contrast: [0.75, 1.25]
brightness: [-20.0, 20.0]
