"""`python -m agent_node --run-config FILE --agent I`: one agent process (agent_node.process)."""

import sys

import agent_node.lean  # noqa: F401 - first: keeps OpenSSL's libcrypto out of the process
from agent_node.process import main

sys.exit(main())
