# Run directories of DESIGN.md and a train.log in each; the basic (sequential) launcher.
defaults:
  - override hydra_logging: default
  - override job_logging: default

run:
  dir: ${paths.log_dir}/${oc.select:task.name,none}/${experiment_name}/${now:%Y-%m-%d_%H-%M-%S}
sweep:
  # Relative to the launch directory: hydra.runtime.cwd is not known yet when the sweeper starts.
  dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
  subdir: ${hydra.job.num}
job:
  chdir: false
job_logging:
  handlers:
    file:
      filename: ${hydra.runtime.output_dir}/${hydra.job.name}.log

help:
  app_name: vloc-${hydra.job.name}
  header: |
    ${hydra.help.app_name}: part of vloc (visual localization for drones). Arguments are Hydra
    overrides, key=value, composed onto configs/${hydra.job.config_name}.yaml.

    Examples:
      vloc-train experiment=quickstart                     train, test, export, loop queries
      vloc-train experiment=siamese_yolov5_cpu trainer.max_epochs=3 seed=1
      vloc-train ckpt_path=<run>/checkpoints/last.ckpt     resume a run in place
      vloc-train -m experiment=siamese_yolov5,siamese_resnet   one job per experiment
      vloc-eval ckpt_path=<run>/checkpoints/best.ckpt [data=pairs_nordland]
      vloc-export ckpt_path=<run>/checkpoints/best.ckpt [export.out=model.onnx]
      vloc-bench bench.models=[siamese_yolov5,siamese_resnet] bench.imgsz=[224]
      ... --cfg job                                         print the composed config, run nothing
  footer: |
    Run directories: outputs/<task>/<experiment>/<time>/ (see README.md, "The run directory").
    Powered by Hydra (https://hydra.cc). Use --hydra-help to view Hydra specific help.
  template: |
    ${hydra.help.header}
    == Config groups (choose with group=option) ==
    $APP_CONFIG_GROUPS

    == Config ==
    Override anything in the config (foo.bar=value)

    $CONFIG

    ${hydra.help.footer}
