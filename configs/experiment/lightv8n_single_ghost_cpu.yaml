# @package _global_
# lightv8n_cpu with one GhostConv per head branch (configs/model/lightv8n_single_ghost.yaml): the same data,
# schedule and loss, for the accuracy beside the latency of that layout (issue 15).
#   vloc-train experiment=lightv8n_single_ghost_cpu
defaults:
  - lightv8n_cpu
  - override /model: lightv8n_single_ghost
  - _self_

experiment_name: lightv8n_single_ghost_cpu
tags: [seed002, cpu, Lightv8n-single-ghost]
