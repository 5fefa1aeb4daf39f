"""Helpers shared by the entry points: provenance, cost figures, metrics.json, user-facing errors."""
