# momarl-rename: import-name guard
if __name__ != "momarl.env_server":  # this folder imported under its bare name (the repository root on sys.path)
    raise ImportError(f"import momarl.env_server, not {__name__} (a second copy of the package)")
