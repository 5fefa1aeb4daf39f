"""vloc training side: models, losses, data, Lightning modules, metrics, export and command-line tools."""

__version__ = "0.1.0"
