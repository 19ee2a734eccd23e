"""One agent = one OS process, talking only to its graph neighbours over Zenoh (docs/DESIGN.md)."""

__version__ = "0.1.0"  # the distribution's version (pyproject.toml reads it from here); checkpoints carry it

# momarl-rename: import-name guard
if __name__ != "momarl.agent_node":  # this folder imported under its bare name (the repository root on sys.path)
    raise ImportError(f"import momarl.agent_node, not {__name__} (a second copy of the package)")
