"""`momarl compose`: the generated compose file, and the distributed run as containers on a real Docker Engine."""

from __future__ import annotations

import pytest

from agent_node.netconfig import NetworkConfig, agent_session_config, env_session_config


# ----------------------------------------------------------------------------- endpoint split (no Docker)
def test_listen_endpoint_split():
    """Containers listen on tcp/0.0.0.0:7447 and are reached by their service name."""
    net = NetworkConfig(run_id="r", agents=[f"tcp/agent-{i}:7447" for i in range(3)], env_server="tcp/env-server:7447",
                        agents_listen=["tcp/0.0.0.0:7447"] * 3, env_server_listen="tcp/0.0.0.0:7447")
    conf, _ = agent_session_config(net, 2, (0, 1))
    assert conf["listen"]["endpoints"] == ["tcp/0.0.0.0:7447"]
    assert conf["connect"]["endpoints"] == ["tcp/agent-0:7447", "tcp/agent-1:7447", "tcp/env-server:7447"]
    conf, _ = env_session_config(net)
    assert conf["listen"]["endpoints"] == ["tcp/0.0.0.0:7447"] and conf["connect"]["endpoints"] == []
    # default: listen where the others connect
    plain = NetworkConfig(run_id="r", agents=["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"], env_server="tcp/127.0.0.1:3")
    assert agent_session_config(plain, 1, (0,))[0]["listen"]["endpoints"] == ["tcp/127.0.0.1:2"]
    assert env_session_config(plain)[0]["listen"]["endpoints"] == ["tcp/127.0.0.1:3"]
    with pytest.raises(ValueError, match="agents_listen lists 1 endpoints for 2 agents"):
        NetworkConfig(run_id="r", agents=["tcp/a:1", "tcp/b:1"], env_server="tcp/e:1", agents_listen=["tcp/0.0.0.0:1"])
    with pytest.raises(ValueError, match="not a Zenoh endpoint"):
        NetworkConfig(run_id="r", agents=["tcp/a:1"], env_server="tcp/e:1", env_server_listen="0.0.0.0")
