"""The agent OS process: one AgentHost (agent_node.agent_host) on Zenoh links.

    python -m momarl.agent_node --run-config RUN_DIR/run_config.json --agent I     (or `momarl agent ...`)

It hosts exactly the state machine the in-process engine hosts, `DistributedAgent(i, graph, spec, cfg.params,
cfg.seed)`, with the graph from the run config and the sizes from its env_spec (it never builds the environment),
and answers its requests through the env server (own actions out, own state and reward in) and one Zenoh key per
directed link to each graph neighbour. Protocol: docs/PROTOCOL.md; outputs: agent_node.agent_host.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .agent_host import AgentHost
from .runtime import protocol as P
from .runtime.config import UserError, build_graph_from_config
from .runtime.links import MonotonicClock, ZenohLinks
from .runtime.process_frame import EXIT_CONFIG, ProcessFailure, run_process, run_profiled
from .runtime.runconfig import RunFile
from .runtime.rundir import RunDir
from .runtime.sessions import agent_session_config
from .runtime.sizes import transport_limit


def add_agent_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run-config", type=Path, required=True, help="run_config.json written by `momarl launch`")
    p.add_argument("--agent", type=int, required=True, help="agent id i (0-based)")
    p.add_argument("--run-dir", type=Path, help="where to write outputs (default: the run config's folder)")


def run_agent(run_config: Path, agent: int, run_dir: Path | None = None) -> int:
    def body(run_file: RunFile, log) -> None:
        cfg, net, _ = run_file
        if cfg.algorithm != "distributed":
            raise ProcessFailure("the multi-process runtime runs algorithm = distributed only", EXIT_CONFIG)
        if not 0 <= agent < cfg.env.n_agents:
            raise ProcessFailure(f"--agent {agent} outside 0..{cfg.env.n_agents - 1}", EXIT_CONFIG)
        files = RunDir(run_dir or Path(run_config).parent)
        files.agents.mkdir(parents=True, exist_ok=True)
        try:
            graph = build_graph_from_config(cfg.env)
        except UserError as e:
            raise ProcessFailure(str(e), EXIT_CONFIG) from None
        neighbours = graph.neighbours(agent)  # the session connects to them
        conf, dict_file = agent_session_config(net, agent, neighbours, files.agents,
                                               transport_limit(cfg.params, run_file.spec, graph, net.max_message_bytes))
        with ZenohLinks(conf, P.agent_endpoint(net.run_id, agent, neighbours), dict_file, net.express,
                        MonotonicClock()) as links:
            run_profiled(f"agent_{agent}", AgentHost(run_file, agent, files.root, log, links).run)

    return run_process(f"agent-{agent}", f"agent {agent}", run_config, body)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="momarl agent", description="one agent of a multi-process run over Zenoh")
    add_agent_flags(p)
    args = p.parse_args(argv)
    return run_agent(args.run_config, args.agent, args.run_dir)


if __name__ == "__main__":
    sys.exit(main())
