# The sequential launcher (Hydra's default), named so hydra=basic reads like the others.
defaults:
  - default
  - override launcher: basic
