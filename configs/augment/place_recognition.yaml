# Place-recognition training augmentation that imitates the changes between real visits:
# vloc_train.data.place_augment.PlaceAugment (albumentations), per image, in this order: a random
# resized crop whose aspect ratio follows the source frame's (so a 64x32 Nordland frame is never
# stretched), a perspective warp (viewing angle), colour jitter + gamma + occasional grey (season,
# weather, time of day, camera), Gaussian or motion blur, Gaussian sensor noise.
# The place datamodules (configs/data/places_*.yaml) take it as data.augmentation: ${augment};
# override one value with augment.noise_p=0.0, or switch it off with data.augment=false.
_target_: vloc_train.data.place_augment.PlaceAugment
# The data config's input size; 224 (data=pairs' size) when the group is composed without one.
size: ${oc.select:data.image_size,224}
crop_scale: [0.6, 1.0]
# Multiplies the source's width/height: 1.0 keeps the frame's own aspect.
crop_ratio: [0.85, 1.15]
perspective_p: 0.5
perspective_scale: [0.02, 0.08]
jitter_p: 0.8
brightness: 0.4
contrast: 0.4
saturation: 0.4
hue: 0.05
gamma_p: 0.3
gamma: [0.7, 1.4]
grey_p: 0.1
blur_p: 0.3
blur_sigma: [0.1, 1.2]
motion_blur_p: 0.2
motion_blur_kernel: [3, 5]
noise_p: 0.3
# Fraction of the 0..255 range.
noise_std: [0.01, 0.04]
# null: from the run seed (seed_everything); an int fixes the stream.
seed: null
