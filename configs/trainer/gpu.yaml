# One GPU. Mixed precision is a good default on GPUs; set trainer.precision=32-true to match CPU numerics.
defaults:
  - default

accelerator: gpu
devices: 1
precision: 16-mixed
deterministic: false
