"""The dataset presets of ``vloc-data generate``: one module each, with ``write_dataset(out, seed, size, progress, writer)``."""
