"""`python -m momarl.agent_node --run-config FILE --agent I`: one agent process (agent_node.process)."""

import sys

import momarl.agent_node.runtime.lean  # noqa: F401 - first: keeps OpenSSL's libcrypto out of the process
from momarl.agent_node.process import main

sys.exit(main())
