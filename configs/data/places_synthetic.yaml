# The synthetic pairs set as place batches (a place = a positive pair's two views; an image seen
# only in negative pairs is a place of its own, its views differing by augmentation only).
# Validation and test are the synthetic set's; Nordland is never seen in training.
defaults:
  - pairs
  - /augment@_global_.augment: place_recognition
  - _self_
_target_: vloc_train.data.places_datamodule.PlaceDataModule
places_per_batch: 16
views_per_place: 2
batches_per_epoch: null
extra_train: []
source_weights: null
augmentation: ${augment}
sampler_seed: null
cache_images: true
