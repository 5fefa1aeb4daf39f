# Sample input images of the first validation batch to TensorBoard, once per epoch.
tensorboard_samples:
  _target_: vloc_train.lit.callbacks.TensorBoardSamples
  every_n_epochs: 1
