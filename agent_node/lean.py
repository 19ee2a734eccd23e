"""Imported first by the agent process's entry point (`python -m agent_node`), before anything imports hashlib.

pydantic imports `secrets`, whose `hmac` loads OpenSSL's libcrypto through `_hashlib`: 3.4 MB resident in every
process. An agent process hashes nothing (TLS is Zenoh's own, in Rust); without `_hashlib`, hashlib and hmac use
CPython's built-in implementations (md5, sha1, sha2, sha3, blake2). benchmarks/bench_memory.py measures it.
"""

import sys

sys.modules.setdefault("_hashlib", None)  # `import _hashlib` raises ImportError; hashlib and hmac fall back
