# @package _global_
# Optuna (TPE) search over the Siamese learning rate, margin and embedding size, maximising
# the task's monitored metric (val/auc_roc) returned by vloc-train.
#   vloc-train -m experiment=quickstart hparams_search=siamese_optuna hydra.sweeper.n_trials=20
defaults:
  - override /hydra/sweeper: optuna

hydra:
  mode: MULTIRUN
  sweeper:
    _target_: hydra_plugins.hydra_optuna_sweeper.optuna_sweeper.OptunaSweeper
    storage: null
    study_name: ${experiment_name}_search
    n_jobs: 1
    direction: maximize
    n_trials: 20
    sampler:
      _target_: optuna.samplers.TPESampler
      seed: ${seed}
      n_startup_trials: 5
    params:
      model.lr: interval(0.005, 0.2)
      model.margin: choice(0.5, 1.0, 2.0)
      model.embedding_dim: choice(128, 256, 1000)
