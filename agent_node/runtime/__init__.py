"""What the agent and env-server processes share: links, sessions, codec, receive, faults, run directory."""
