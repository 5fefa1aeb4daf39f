# Place-recognition pairs (DESIGN.md layout): DIR/train.csv, val.csv (else an 80/20 split), test.csv.
# The synthetic world's "pairs" preset is rendered when data_dir is missing, but only when data_dir
# is the synthetic set's own folder (generated_dir, datasets/<preset>_<size>): a folder you name
# (data.data_dir=...) is never rendered into, a missing one is an error.
# preset pairs = the hard world (seasons, weather, shadows, viewpoint/altitude change, partial
# overlap, neighbouring places on the same visit as negatives; raw pixels ROC AUC 0.59 on its test
# split); data=pairs_easy is the easier set of earlier versions. Both: docs/synthetic_world.md.
_target_: vloc_train.data.pairs_datamodule.PairDataModule
data_dir: ${paths.data_dir}/pairs_small
train_csv: train.csv
val_csv: val.csv
test_csv: test.csv
image_size: 224
# The paper: 11 pairs per batch.
batch_size: 11
eval_batch_size: 64
num_workers: 0
# The paper's augmentation: random crop + Gaussian blur (motion-blur stand-in).
augment: true
crop_scale: [0.7, 1.0]
blur_probability: 0.5
blur_sigma: [0.1, 1.5]
# Colour jitter is not in the paper (0 = off); per-image input normalisation already removes most of it.
color_jitter_probability: 0.0
# null: reproducible from the run seed (seed_everything); an int fixes the augmentation stream.
augment_seed: null
val_fraction: 0.2
split_seed: 0
generate_if_missing: true
preset: pairs
generate_seed: 0
generate_size: small
generated_dir: ${paths.data_dir}/${.preset}_${.generate_size}
cache_images: false
validate: true
max_pairs: null
