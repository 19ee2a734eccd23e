"""Imported first by the agent process's entry point (`python -m momarl.agent_node`), before anything imports pydantic.

- pydantic imports `secrets`, whose `hmac` loads OpenSSL's libcrypto through `_hashlib`, resident in every
  process. An agent process hashes nothing (TLS is Zenoh's own, in Rust); without `_hashlib`, hashlib and hmac use
  CPython's built-in implementations (md5, sha1, sha2, sha3, blake2).
- pydantic's plugin loader (`pydantic.plugin._loader`, asked when the first model is built) imports
  importlib.metadata, with email, csv and zipfile, and scans every installed distribution for `pydantic` entry
  points. An agent process uses no pydantic plugin, so it gets the loader's own answer for
  PYDANTIC_DISABLE_PLUGINS=__all__ (no plugins) without the scan.

benchmarks/bench_memory.py measures what each import costs (docs/BENCHMARKS.md, "Memory per process");
tests/test_process_memory.py checks both.
"""

import sys
import types

sys.modules.setdefault("_hashlib", None)  # `import _hashlib` raises ImportError; hashlib and hmac fall back

if "pydantic.plugin._loader" not in sys.modules:
    _no_plugins = types.ModuleType("pydantic.plugin._loader", "No pydantic plugins (momarl.agent_node.runtime.lean).")
    _no_plugins.get_plugins = lambda: ()
    sys.modules["pydantic.plugin._loader"] = _no_plugins
