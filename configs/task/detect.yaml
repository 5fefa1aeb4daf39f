# Object / marker detection (seeds 001, 002).
name: detect
monitor: val/map50_95
monitor_mode: max
