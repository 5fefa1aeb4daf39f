# Lightv8n with one GhostConv per head branch (head gdetect_single) instead of two: the other reading of
# the paper's "two parallel convolution layers" (the box and class branches as the two layers). Cheaper
# to run (GFLOPs 0.55x YOLOv8n's against 0.62x at nc 13; docs/detection.md); the paper-faithful
# default stays model=lightv8n.
defaults:
  - lightv8n
  - _self_

head: gdetect_single
