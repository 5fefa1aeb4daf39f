# @package _global_
# Optuna (TPE) search over the Siamese learning rate, margin and embedding size, maximising
# the task's monitored metric (val/auc_roc) returned by vloc-train.
#   vloc-train -m experiment=quickstart hparams_search=siamese_optuna hydra.sweeper.n_trials=20
# The space holds the defaults: lr 0.003 (quickstart) and 0.1 (the paper's, model/siamese_yolov5),
# margin 5 (quickstart and the model config; margin 1 lets the 1000-d sigmoid embeddings collapse), 1000-d embeddings.
#
# Resumable: with a SQLite storage every finished trial is in the file, and the same command run
# again (after a kill, or for more trials) loads the study and adds hydra.sweeper.n_trials more:
#   vloc-train -m experiment=quickstart hparams_search=siamese_optuna hydra.sweeper.storage=sqlite:///quickstart_search.db
# (sqlite:/// + a path relative to the launch directory, sqlite://// + an absolute one).
defaults:
  - override /hydra/sweeper: optuna

hydra:
  mode: MULTIRUN
  sweeper:
    _target_: hydra_plugins.hydra_optuna_sweeper.optuna_sweeper.OptunaSweeper
    # null: in memory, gone with the process; a sqlite:/// URL makes the search resumable (above).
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
      model.lr: tag(log, interval(0.001, 0.2))
      model.margin: choice(1.0, 2.0, 5.0, 10.0)
      model.embedding_dim: choice(128, 256, 1000)
