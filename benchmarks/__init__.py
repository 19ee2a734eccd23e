"""The benchmark scripts and their tools: a package, so a script imports its helpers as `benchmarks.<module>`.
Run a script from the repository root as `python -m benchmarks.<name> [--quick]`."""
