# momarl-rename: import-name guard
if __name__ != "momarl.launch":  # this folder imported under its bare name (the repository root on sys.path)
    raise ImportError(f"import momarl.launch, not {__name__} (a second copy of the package)")
