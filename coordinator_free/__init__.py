# momarl-rename: import-name guard
if __name__ != "momarl.coordinator_free":  # this folder imported under its bare name (the repository root on sys.path)
    raise ImportError(f"import momarl.coordinator_free, not {__name__} (a second copy of the package)")
