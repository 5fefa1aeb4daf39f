# Local parallel sweeps: vloc-train -m hydra=joblib experiment=a,b,c
# Each job runs in its own process; keep n_jobs x trainer threads <= CPU cores.
defaults:
  - default
  - override launcher: joblib

launcher:
  n_jobs: 2
  backend: loky
