"""`python -m agent_node --run-config FILE --agent I`: one agent process (agent_node.process)."""

import sys

from agent_node.process import main

sys.exit(main())
