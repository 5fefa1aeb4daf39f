# No callbacks at all (no checkpoints): for quick experiments only.
{}
