# Detection training augmentation: vloc_train.data.augment.DetectAugment, what the detection
# datamodule runs on every training sample (in this order, drawn from (seed, epoch, index)):
# mosaic of four images on a 2S x 2S canvas with probability `mosaic` (off for the datamodule's
# last close_mosaic epochs), one random zoom 1 +- random_scale and translation +- translate x S
# into S x S (boxes cut to slivers are dropped), HSV gains 1 +- (hsv_h, hsv_s, hsv_v), then
# horizontal / vertical flips with probability fliplr / flipud.
# configs/data/markers.yaml takes its values from this file (data.mosaic: ${augment.mosaic}, ...),
# so editing it, or overriding augment.fliplr=0.5 (or data.fliplr=0.5), changes detection training.
# These are the markers set's values: ultralytics' defaults, except no flips because markers are
# chiral (a mirrored marker is another pattern); enable fliplr for object sets. DetectAugment's
# other arguments, flip_idx (pose keypoints) and fill (114, the letterbox grey), are not
# datamodule settings: training uses their defaults.
_target_: vloc_train.data.augment.DetectAugment
mosaic: 1.0
random_scale: 0.5  # ultralytics: scale
translate: 0.1
hsv_h: 0.015
hsv_s: 0.7
hsv_v: 0.4
fliplr: 0.0
flipud: 0.0
