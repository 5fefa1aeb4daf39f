# Semantic segmentation, optionally with detection (seed 003).
name: segment
monitor: val/miou
monitor_mode: max
