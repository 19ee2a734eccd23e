"""One agent = one OS process, talking only to its graph neighbours over Zenoh (docs/DESIGN.md)."""

__version__ = "0.1.0"  # the distribution's version (pyproject.toml reads it from here); checkpoints carry it
