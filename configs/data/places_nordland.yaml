# Nordland as place batches for metric learning: vloc_train.data.places_datamodule.PlaceDataModule.
# Training batches are places_per_batch places (a place = its summer and its winter frame) x
# views_per_place augmented views; val.csv / test.csv stay pairs, scored as with data=pairs_nordland.
# Make the pairs first (train = first 70 % of the track, val the next 10 %, test the last 20 %):
#   vloc-data convert nordland ../shared/data/nordland_tiny_64x32 --out datasets/nordland_pairs --split 0.7,0.1,0.2 --sequential
defaults:
  - pairs_nordland
  - /augment@_global_.augment: place_recognition
  - _self_
_target_: vloc_train.data.places_datamodule.PlaceDataModule
places_per_batch: 16
views_per_place: 2
# null: one pass over the places per epoch.
batches_per_epoch: null
extra_train: []
source_weights: null
augmentation: ${augment}
sampler_seed: null
