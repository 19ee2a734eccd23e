"""The multi-process runtime's run-config file: the RunConfig plus `env_spec` and `network` sections.

`<run_dir>/run_config.json` holds the fields of agent_node.runtime.config.RunConfig at the top level and two
extra keys: `env_spec` (the sizes an agent needs, netmodels.EnvSpecModel) and `network` (netmodels.NetworkConfig:
the run id, every process's listen endpoint, the deadlines, usrpwd authentication and optional mutual TLS).
Every process of a run (env server, agents) reads this one file, so agents may sit on different hosts:
endpoints are plain Zenoh locators (tcp/<host>:<port>, or tls/<host>:<port> with `tls`).
"""

from __future__ import annotations

import json
import secrets
from pathlib import Path
from typing import NamedTuple

from pydantic import ValidationError

from momarl.coordinator_free.agent import EnvSpec

from .config import RunConfig, UserError, build_graph_from_config, format_validation_error
from .netmodels import ENV_PRINCIPAL, Deadlines, EnvSpecModel, NetworkConfig, TlsConfig, UsrPwdAuth, agent_principal
from .rundir import atomic_write
from .sizes import largest_message_bound
from .tls import generate_run_pki

# Zenoh's low-latency transport does not fragment. Measured with eclipse-zenoh 1.10.2 on tcp/ (`python
# benchmarks/zenoh_floor.py sizes ...`): messages of up to 49000 bytes arrive, one of 49152 (48 KiB) or more closes the
# link (the peers then lose each other). The margin below that is deliberate; tests/test_links.py sends a message
# of this size over such a link.
LOWLATENCY_MAX_BYTES = 32 * 1024


def free_ports(n: int, host: str = "127.0.0.1") -> list[int]:
    """n distinct TCP ports that are free right now (bound and released; a small race remains)."""
    import socket  # here: the launcher's, not a runtime process's (socket and selectors would stay resident there)

    socks, ports = [], []
    try:
        while len(ports) < n:
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.bind((host, 0))
            socks.append(s)
            ports.append(s.getsockname()[1])
    finally:
        for s in socks:
            s.close()
    return ports


def random_passwords(principals: list[str]) -> UsrPwdAuth:
    return UsrPwdAuth(passwords={p: secrets.token_hex(16) for p in principals})


def default_network(n_agents: int, run_id: str | None = None, host: str = "127.0.0.1", auth: bool = False,
                    deadlines: Deadlines | None = None, tls_dir: Path | None = None, **kw) -> NetworkConfig:
    """Loopback (or `host`) endpoints on free ports; random passwords when auth is on; with tls_dir, tls/
    endpoints and a new run CA + one certificate per process written there (agent_node/runtime/tls.py)."""
    ports = free_ports(n_agents + 1, host)
    proto = "tls" if tls_dir is not None else "tcp"
    shown = f"[{host}]" if ":" in host else host
    net = NetworkConfig(
        run_id=run_id or secrets.token_hex(6),
        agents=[f"{proto}/{shown}:{p}" for p in ports[1:]],
        env_server=f"{proto}/{shown}:{ports[0]}",
        deadlines=deadlines or Deadlines(),
        auth=random_passwords([ENV_PRINCIPAL] + [agent_principal(i) for i in range(n_agents)]) if auth else None,
        tls=TlsConfig(dir=str(Path(tls_dir).resolve())) if tls_dir is not None else None,
        **kw,
    )
    if net.tls_on:
        generate_run_pki(Path(net.tls.dir), net.san_hosts())
    return net


class RunFile(NamedTuple):
    """The contents of run_config.json."""

    cfg: RunConfig
    net: NetworkConfig
    spec: EnvSpec


def write_run_config(path: Path, cfg: RunConfig, net: NetworkConfig, spec: EnvSpec) -> None:
    """Written atomically, readable by the owner only (it may hold passwords)."""
    data = json.loads(cfg.model_dump_json())
    data["network"] = json.loads(net.model_dump_json())
    data["env_spec"] = EnvSpecModel.of(spec).model_dump(mode="json")
    atomic_write(Path(path), (json.dumps(data, indent=2) + "\n").encode(), mode=0o600)


def read_run_config(path: Path) -> RunFile:
    """Raises UserError on a bad file."""
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise UserError(f"run config not found: {path}") from None
    except json.JSONDecodeError as e:
        raise UserError(f"{path}: invalid JSON: {e}") from None
    if not isinstance(data, dict) or "network" not in data or "env_spec" not in data:
        raise UserError(f"{path}: no 'network' or 'env_spec' section (write it with `momarl launch`)")
    net_data = data.pop("network")
    spec_data = data.pop("env_spec")
    try:
        cfg = RunConfig.model_validate(data)
        net = NetworkConfig.model_validate(net_data)
        spec = EnvSpecModel.model_validate(spec_data).spec()
    except ValidationError as e:
        raise UserError(f"{path}: {format_validation_error(e)}") from None
    if len(net.agents) != cfg.env.n_agents:
        raise UserError(f"{path}: network.agents lists {len(net.agents)} endpoints for {cfg.env.n_agents} agents")
    if spec.n_agents != cfg.env.n_agents:
        raise UserError(f"{path}: env_spec.n_agents = {spec.n_agents} but env.n_agents = {cfg.env.n_agents}")
    largest = largest_message_bound(cfg.params, spec, build_graph_from_config(cfg.env))
    if net.lowlatency is None:
        net = net.model_copy(update={"lowlatency": largest <= LOWLATENCY_MAX_BYTES})
    elif net.lowlatency and largest > LOWLATENCY_MAX_BYTES:
        raise UserError(f"{path}: network.lowlatency is true, but this run's messages can reach {largest} bytes and "
                        f"Zenoh's low-latency transport (no fragmentation) is used only up to {LOWLATENCY_MAX_BYTES}; "
                        "set it to null or false")
    return RunFile(cfg, net, spec)
