# Place recognition / loop closure from image pairs (seed 000).
name: siamese
monitor: val/auc_roc
monitor_mode: max
