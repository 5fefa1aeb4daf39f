# MLflow tracking into a local SQLite store inside the run (no server): <run>/mlflow.db, artifacts in <run>/mlartifacts/.
#   vloc-train experiment=quickstart logger=mlflow                  MLflow only
#   vloc-train experiment=quickstart 'logger=[default,mlflow]'      with TensorBoard and CSV
#   mlflow ui --backend-store-uri sqlite:///outputs/siamese/quickstart/<time>/mlflow.db    browse it
# (MLflow 3 refuses its old file:./mlruns store unless MLFLOW_ALLOW_FILE_STORE=true; SQLite is its local default.)
# Needs the mlflow package (pip install mlflow); point tracking_uri at a shared store or a server
# (logger.mlflow.tracking_uri=http://host:5000) to collect many runs in one place.
mlflow:
  _target_: lightning.pytorch.loggers.MLFlowLogger
  experiment_name: ${experiment_name}
  run_name: ${oc.select:task.name,none}/${experiment_name}
  tracking_uri: sqlite:///${paths.output_dir}/mlflow.db
  artifact_location: ${paths.output_dir}/mlartifacts
  tags:
    seed: ${seed}
  log_model: false
