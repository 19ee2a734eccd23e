"""The multi-process runtime's run-config file: the RunConfig plus `env_spec` and `network` sections.

`<run_dir>/run_config.json` holds the fields of agent_node.runtime.config.RunConfig at the top level and two
extra keys: `env_spec` (the sizes an agent needs, EnvSpecModel below) and `network` (NetworkConfig below:
the run id, every process's listen endpoint, the deadlines, usrpwd authentication and optional mutual TLS).
Every process of a run (env server, agents) reads this one file, so agents may sit on different hosts:
endpoints are plain Zenoh locators (tcp/<host>:<port>, or tls/<host>:<port> with `tls`).

This module also builds each process's Zenoh configuration (see docs/PROTOCOL.md, "Sessions").
"""

from __future__ import annotations

import json
import os
import re
import secrets
from pathlib import Path
from typing import Annotated, Literal, NamedTuple

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from momarl.coordinator_free.agent import EnvSpec

from . import keys as K
from .config import RunConfig, UserError, build_graph_from_config, format_validation_error
from .rundir import atomic_write
from .sizes import largest_message_bound
from .tls import CA_FILE, cert_file, endpoint_host, generate_run_pki, key_file

ENV_PRINCIPAL = "env"
INSECURE_WARNING = ("momarl {cmd}: warning: --insecure: no authentication; any process that reaches an endpoint "
                    "can read every message of the run and send its own")
RUN_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")  # a run id, also the name of a compose run (launch.compose)
_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic)/.+:\d{1,5}$")


def agent_principal(i: int) -> str:
    return f"agent-{i}"


class Deadlines(BaseModel):
    """Every wait of every process ends at one of these deadlines (seconds)."""

    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True, frozen=True)

    env_step_timeout_s: float = Field(30.0, gt=0)
    """Env server: longest wait, after the first action of a step arrived, for the other agents' actions
    (then the missing ones are replaced by `missing_action`, or the server stops if that is null)."""
    env_reply_timeout_s: float | None = Field(None, gt=0)
    """Agent: longest wait for the env server's reply to one request, then it exits with an error; must exceed
    env_step_timeout_s (the server may wait that long for a slow agent). None: 2 * env_step_timeout_s + 1."""
    neighbour_round_timeout_s: float = Field(10.0, gt=0)
    """Agent: longest wait for the neighbours' messages of one round; at the deadline the agent goes on with
    what arrived (the state machine substitutes stale values and counts the miss)."""
    startup_timeout_s: float = Field(60.0, gt=0)
    """Every process: longest wait for its peers to be up (liveliness) and for the first env reply;
    the launcher: longest wait for the whole run to be ready."""
    idle_timeout_s: float = Field(600.0, gt=0)
    """Env server: longest time without any valid action (e.g. all agents gone); then it exits with an error."""
    finish_timeout_s: float = Field(600.0, gt=0)
    """The launcher: longest wait, once one process has finished the run (exit 0, so every env step is done), for
    the others to exit; then it kills them and fails naming them (a stopped or hung process would keep it waiting)."""
    env_return_timeout_s: float | None = Field(None, gt=0)
    """Agent: after the env server left, longest wait for a restarted one (`--restarts`, compose's restart policy;
    its liveliness token names the iteration every agent redoes), then it exits with an error. None:
    startup_timeout_s."""
    round_schedule: Literal["adaptive", "lockstep"] = "adaptive"
    """Agent: when a neighbour round closes (docs/PROTOCOL.md, "Deadlines"). adaptive: a link the fault model cannot
    drop in that iteration (no faults, or no drop and no partition on it) waits for its message, up to
    neighbour_round_timeout_s, so a fault-free run gives exactly the theta of `momarl train`; a link it can drop
    closes at a deadline that follows the measured arrival times (RFC 6298: smoothed delay + 4 x its variation,
    doubled after a miss), and a message that comes after its round closed is still used where the protocol allows
    (ratio consensus: its running sums; relay: its trajectories): fast under loss, not bit-identical to `momarl
    train` then. lockstep: every round waits for every live neighbour (with injected faults: fixed slots of
    faults.round_timeout_ms), so a run gives exactly the theta of `momarl train`, also under injected faults."""
    adaptive_min_ms: float = Field(2.0, gt=0)
    """adaptive: the floor of a link's round deadline (milliseconds after the round started)."""
    adaptive_initial_ms: float = Field(1000.0, gt=0)
    """adaptive: a link's round deadline before its first measured arrival (milliseconds); RFC 6298's initial RTO.
    Below a link's delay, both ends wait alike for the first messages, and the samples less the senders' lag teach
    a deadline far below the delay (docs/PROTOCOL.md, "Deadlines")."""

    @model_validator(mode="after")
    def _reply_after_step(self) -> Deadlines:
        if self.env_reply_timeout_s is not None and self.env_reply_timeout_s <= self.env_step_timeout_s:
            raise ValueError("env_reply_timeout_s must exceed env_step_timeout_s")
        if self.adaptive_min_ms / 1000.0 > self.neighbour_round_timeout_s:
            raise ValueError("adaptive_min_ms must not exceed neighbour_round_timeout_s")
        return self

    @property
    def env_return_s(self) -> float:
        return self.env_return_timeout_s if self.env_return_timeout_s is not None else self.startup_timeout_s

    @property
    def env_reply_s(self) -> float:
        return self.env_reply_timeout_s if self.env_reply_timeout_s is not None else 2 * self.env_step_timeout_s + 1


class UsrPwdAuth(BaseModel):
    """Zenoh usrpwd authentication: one user per process; a listener accepts only its graph neighbours."""

    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True, frozen=True)

    enabled: bool = True
    """Turn authentication on."""
    passwords: dict[str, str] = {}
    """Principal ("agent-<i>" or "env") -> password; empty: not provisioned yet (`python -m momarl.agent_node.provision
    FILE` fills it in; a process refuses to start without its password)."""

    @field_validator("passwords")
    @classmethod
    def _no_colons(cls, v: dict[str, str]) -> dict[str, str]:
        for user, pw in v.items():
            if ":" in user or "\n" in user or "\n" in pw or not pw:
                raise ValueError(f"bad credentials for {user!r} (no ':' or newlines, non-empty password)")
        return v


class TlsConfig(BaseModel):
    """Zenoh mutual TLS: every link is tls/ (plain tcp/ refused), both ends show a certificate of the run CA, and
    Zenoh access control admits, per certificate common name, only the messages that process may send."""

    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True, frozen=True)

    enabled: bool = True
    """Turn TLS on."""
    dir: str
    """Absolute path of the folder holding ca.pem, <principal>.pem and <principal>.key (agent_node/runtime/tls.py), as
    the processes see it; empty files: not provisioned yet (`python -m momarl.agent_node.provision FILE`)."""
    access_control: bool = True
    """Zenoh access control by certificate common name: each process accepts from, and sends to, a neighbour
    or the env server only the keys of the protocol between the two (docs/PROTOCOL.md, "Security")."""

    @field_validator("dir")
    @classmethod
    def _absolute(cls, v: str) -> str:
        if not v.startswith("/"):
            raise ValueError(f"tls.dir must be an absolute path, got {v!r}")
        return v


class NetworkConfig(BaseModel):
    """Where every process listens, how long every wait lasts, and who may connect to whom."""

    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True, frozen=True)

    run_id: str
    """Key-expression chunk naming this run (letters, digits, '_' and '-'); every message carries it."""
    agents: list[str]
    """Listen endpoint of agent i (a Zenoh locator such as tcp/10.0.0.7:17447); neighbours connect there."""
    env_server: str
    """Listen endpoint of the env server; every agent connects there."""
    agents_listen: list[str] | None = None
    """Where agent i's session listens when that differs from agents[i], the address the others connect to
    (e.g. tcp/0.0.0.0:7447 in a container that its neighbours reach as tcp/agent-3:7447); None: agents[i]."""
    env_server_listen: str | None = None
    """Where the env server's session listens when that differs from env_server; None: env_server."""
    deadlines: Deadlines = Deadlines()
    """Deadlines of every wait."""
    auth: UsrPwdAuth | None = None
    """usrpwd authentication (None: off, every process accepts a session from anyone who reaches it)."""
    tls: TlsConfig | None = None
    """Mutual TLS with access control (None: off, links are plain tcp/ in clear text)."""
    missing_action: Annotated[int, Field(ge=0)] | Literal["stay"] | None = "stay"
    """Action the env server uses for an agent whose action missed the deadline ("stay": the environment's stay
    action, agent_node.runtime.envs); null: the env server stops with an error instead."""
    max_message_bytes: int | None = Field(None, gt=0)
    """Receivers drop larger messages before decoding; None: a bound derived from the run's sizes."""
    express: bool = True
    """Send every message at once (Zenoh express) instead of batching; lowers latency."""
    lowlatency: bool | None = None
    """Zenoh's low-latency transport (QoS off): less CPU and latency per message (docs/BENCHMARKS.md). It does not
    fragment, and a message too large for one batch closes its link, so it is refused for a run whose largest
    message can exceed LOWLATENCY_MAX_BYTES. None: on exactly when the run's messages fit (read_run_config
    decides; a session built from an undecided config does not use it)."""

    @field_validator("run_id")
    @classmethod
    def _run_id(cls, v: str) -> str:
        if not RUN_ID.match(v):
            raise ValueError(f"run_id must match {RUN_ID.pattern}, got {v!r}")
        return v

    @field_validator("agents")
    @classmethod
    def _endpoints(cls, v: list[str]) -> list[str]:
        for e in v:
            if not _ENDPOINT.match(e):
                raise ValueError(f"not a Zenoh endpoint (proto/host:port): {e!r}")
        if len(set(v)) != len(v):
            raise ValueError("agent endpoints must be distinct")
        return v

    @field_validator("env_server", "env_server_listen")
    @classmethod
    def _env_endpoint(cls, v: str | None) -> str | None:
        if v is not None and not _ENDPOINT.match(v):
            raise ValueError(f"not a Zenoh endpoint (proto/host:port): {v!r}")
        return v

    @field_validator("agents_listen")
    @classmethod
    def _listen_endpoints(cls, v: list[str] | None) -> list[str] | None:
        for e in v or ():
            if not _ENDPOINT.match(e):
                raise ValueError(f"not a Zenoh endpoint (proto/host:port): {e!r}")
        return v

    @model_validator(mode="after")
    def _auth_complete(self) -> NetworkConfig:
        if self.env_server in self.agents:
            raise ValueError("the env server endpoint must differ from every agent endpoint")
        if self.auth is not None and self.auth.enabled and self.auth.passwords:  # {}: to be provisioned
            absent = [p for p in self.principals() if p not in self.auth.passwords]
            if absent:
                raise ValueError(f"auth.passwords lacks {', '.join(absent)}")
        if self.tls_on:
            plain = [e for e in [*self.agents, self.env_server, *(self.agents_listen or []),
                                 *([self.env_server_listen] if self.env_server_listen else [])]
                     if not e.startswith("tls/")]
            if plain:
                raise ValueError(f"with tls every endpoint must be tls/<host>:<port>, got {plain[0]!r}")
        if self.agents_listen is not None and len(self.agents_listen) != len(self.agents):
            raise ValueError(f"agents_listen lists {len(self.agents_listen)} endpoints for {len(self.agents)} agents")
        return self

    def agent_listen(self, i: int) -> str:
        """The endpoint agent i's session listens on."""
        return self.agents[i] if self.agents_listen is None else self.agents_listen[i]

    @property
    def env_listen(self) -> str:
        """The endpoint the env server's session listens on."""
        return self.env_server if self.env_server_listen is None else self.env_server_listen

    @property
    def auth_on(self) -> bool:
        return self.auth is not None and self.auth.enabled

    @property
    def tls_on(self) -> bool:
        return self.tls is not None and self.tls.enabled

    @property
    def secured(self) -> bool:
        """Strangers are refused (usrpwd, TLS or both)."""
        return self.auth_on or self.tls_on

    def principals(self) -> list[str]:
        return [ENV_PRINCIPAL] + [agent_principal(i) for i in range(len(self.agents))]

    def san_hosts(self) -> dict[str, list[str]]:
        """Principal -> the host of its endpoint (the SAN of its certificate)."""
        out = {ENV_PRINCIPAL: [endpoint_host(self.env_server)]}
        out.update({agent_principal(i): [endpoint_host(e)] for i, e in enumerate(self.agents)})
        return out


# ----------------------------------------------------------------------------- the run-config file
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


class EnvSpecModel(BaseModel):
    """The sizes an agent needs of the environment (coordinator_free.agent.EnvSpec), written by the launcher so that
    an agent process never builds the environment; the env server checks them against its own."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    n_agents: int = Field(gt=0)
    n_local_states: int = Field(gt=0)
    n_local_actions: int = Field(gt=0)
    gamma: tuple[float, ...]

    @classmethod
    def of(cls, spec: EnvSpec) -> EnvSpecModel:
        return cls(n_agents=spec.n_agents, n_local_states=spec.n_local_states,
                   n_local_actions=spec.n_local_actions, gamma=tuple(spec.gamma))

    def spec(self) -> EnvSpec:
        return EnvSpec(self.n_agents, self.n_local_states, self.n_local_actions, tuple(self.gamma))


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


# ----------------------------------------------------------------------------- Zenoh session configs
# Zenoh's low-latency transport does not fragment. Measured with eclipse-zenoh 1.10.2 on tcp/ (`python
# benchmarks/zenoh_floor.py sizes ...`): messages of up to 49000 bytes arrive, one of 49152 (48 KiB) or more closes the
# link (the peers then lose each other). The margin below that is deliberate; tests/test_links.py sends a message
# of this size over such a link.
LOWLATENCY_MAX_BYTES = 32 * 1024


def _base(listen: list[str], connect: list[str], lowlatency: bool = False, max_message_size: int | None = None) -> dict:
    """max_message_size: the largest message the session takes in (sizes.transport_limit; None: Zenoh's 1 GiB). A
    larger one is dropped on arrival, before it is reassembled, and the link stays (eclipse-zenoh 1.10.2, the usual
    transport; the low-latency transport never takes more than one 64 KiB batch)."""
    conf = {
        "mode": "peer",
        # No discovery at all: a process talks only to the endpoints it is told to connect to.
        "scouting": {"delay": 0, "multicast": {"enabled": False}, "gossip": {"enabled": False}},
        # Refuse client-mode sessions, which a peer would relay.
        "gateway": {"south": []},
        "listen": {"endpoints": listen},
        "connect": {"endpoints": connect, "retry": {"period_init_ms": 50, "period_max_ms": 500}},
        "transport": {
            # No shared memory: Zenoh 1.x otherwise maps a 16 MiB pool per process, and one of every peer on the
            # host that sent it a message above 3 KiB (a relay message), resident in every agent process;
            # the messages here are small and cross processes that need not share a host.
            "shared_memory": {"enabled": False},
        },
    }
    if lowlatency:  # both ends of a link must ask for it; a link to a session without it uses the usual transport
        conf["transport"]["unicast"] = {"lowlatency": True, "qos": {"enabled": False}}
    if max_message_size is not None:
        conf["transport"]["link"] = {"rx": {"max_message_size": int(max_message_size)}}
    return conf


def _new_private_file(directory: Path, prefix: str, suffix: str) -> tuple[int, str]:
    """What tempfile.mkstemp gives (a new file, created by this call, readable by this user only; a name that is
    there already or a symlink is never opened), without tempfile: it imports shutil, bz2 and lzma, resident
    in every runtime process (docs/BENCHMARKS.md, "Memory per process")."""
    flags = os.O_RDWR | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
    for _ in range(100):
        name = os.path.join(directory, f"{prefix}{secrets.token_hex(8)}{suffix}")
        try:
            return os.open(name, flags, 0o600), name
        except FileExistsError:
            continue
    raise FileExistsError(f"{directory}: no new file name for {prefix}*{suffix} after 100 tries")


def _auth_section(net: NetworkConfig, me: str, allowed: list[str], dictionary_dir: Path) -> dict:
    """usrpwd: my own credentials for the links I open, a dictionary of who may open links to me."""
    pw = net.auth.passwords
    if me not in pw:
        raise UserError(f"network.auth has no password for {me}: provision the run config first "
                        "(python -m momarl.agent_node.provision RUN_CONFIG)")
    fd, name = _new_private_file(dictionary_dir, f"momarl-{me}-", ".users")
    with os.fdopen(fd, "w") as f:
        f.write("".join(f"{u}:{pw[u]}\n" for u in allowed))
    return {"usrpwd": {"user": me, "password": pw[me], "dictionary_file": name}}


def tls_link_section(tls_dir: Path, me: str) -> dict:
    """transport.link of a mutual-TLS session: tls/ links only, my certificate on both sides of a link, the run
    CA as the only root, the server's certificate checked against the host of the endpoint connected to."""
    d = Path(tls_dir)
    files = [d / CA_FILE, cert_file(d, me), key_file(d, me)]
    absent = [f.name for f in files if not f.exists()]
    if absent:
        raise UserError(f"{d}: no {', '.join(absent)}: provision the run config first "
                        "(python -m momarl.agent_node.provision RUN_CONFIG)")
    cert, key = str(cert_file(d, me)), str(key_file(d, me))
    return {"protocols": ["tls"],
            "tls": {"root_ca_certificate": str(d / CA_FILE), "enable_mtls": True,
                    "listen_certificate": cert, "listen_private_key": key,
                    "connect_certificate": cert, "connect_private_key": key,
                    "verify_name_on_connect": True}}


# Message kinds an access-control rule names (Zenoh 1.x); every kind not allowed is denied.
_PUT, _SUB, _TOKEN, _LIVE_SUB = "put", "declare_subscriber", "liveliness_token", "declare_liveliness_subscriber"


class _Acl:
    """Builds one `access_control` section: default deny, per remote principal the (message, flow, keys) allowed."""

    def __init__(self):
        self.rules: list[dict] = []
        self.subjects: list[dict] = []
        self.policies: list[dict] = []

    def peer(self, principal: str, allowed: list[tuple[str, str, list[str]]]) -> None:
        ids = []
        for k, (message, flow, keys) in enumerate(allowed):
            rid = f"{principal}-{k}"
            self.rules.append({"id": rid, "messages": [message], "flows": [flow], "permission": "allow",
                               "key_exprs": keys})
            ids.append(rid)
        self.subjects.append({"id": principal, "cert_common_names": [principal]})
        self.policies.append({"id": f"{principal}-policy", "rules": ids, "subjects": [principal]})

    def section(self) -> dict:
        return {"enabled": True, "default_permission": "deny", "rules": self.rules, "subjects": self.subjects,
                "policies": self.policies}


def agent_access_control(run: str, i: int, neighbours: tuple[int, ...]) -> dict:
    """Agent i: with neighbour j only link/j/i/nb in and link/i/j/nb out; with the env server only env/i/obs in and
    env/i/act out; subscriptions and liveliness tokens restricted the same way. Anything else from anyone: denied."""
    acl = _Acl()
    every = [K.run_keys(run)]
    for j in neighbours:
        acl.peer(agent_principal(j), [
            (_PUT, "ingress", [K.link_key(run, j, i)]),
            (_PUT, "egress", [K.link_key(run, i, j)]),
            (_SUB, "ingress", [K.link_sub_key(run, j)]),
            (_SUB, "egress", [K.link_sub_key(run, i)]),
            (_TOKEN, "ingress", K.token_keys(run, j)),
            (_TOKEN, "egress", K.token_keys(run, i)),
            (_LIVE_SUB, "ingress", every),
            (_LIVE_SUB, "egress", every),
        ])
    acl.peer(ENV_PRINCIPAL, [
        (_PUT, "ingress", [K.obs_key(run, i)]),
        (_PUT, "egress", [K.act_key(run, i)]),
        (_SUB, "ingress", [K.act_sub_key(run)]),
        (_SUB, "egress", [K.obs_key(run, i)]),
        (_TOKEN, "ingress", K.token_keys(run, None)),
        (_TOKEN, "egress", K.token_keys(run, i)),
        (_LIVE_SUB, "ingress", every),
        (_LIVE_SUB, "egress", every),
    ])
    return acl.section()


def env_access_control(run: str, n: int) -> dict:
    """The env server: with agent i only env/i/act in and env/i/obs out (and i's own liveliness tokens)."""
    acl = _Acl()
    every = [K.run_keys(run)]
    for i in range(n):
        acl.peer(agent_principal(i), [
            (_PUT, "ingress", [K.act_key(run, i)]),
            (_PUT, "egress", [K.obs_key(run, i)]),
            (_SUB, "ingress", [K.obs_key(run, i)]),
            (_SUB, "egress", [K.act_sub_key(run)]),
            (_TOKEN, "ingress", K.token_keys(run, i)),
            (_TOKEN, "egress", K.token_keys(run, None)),
            (_LIVE_SUB, "ingress", every),
            (_LIVE_SUB, "egress", every),
        ])
    return acl.section()


def _secure(conf: dict, net: NetworkConfig, me: str, allowed: list[str], dictionary_dir: Path | None,
            acl) -> Path | None:
    """Adds usrpwd (auth), mutual TLS and access control (tls) to conf; -> the dictionary file or None."""
    dict_file = None
    transport: dict = conf.setdefault("transport", {})
    if net.auth_on:
        if dictionary_dir is None:
            import tempfile  # only here: the runtime processes pass their run directory (see _new_private_file)

            dictionary_dir = Path(tempfile.gettempdir())
        sec = _auth_section(net, me, allowed, dictionary_dir)
        dict_file = Path(sec["usrpwd"]["dictionary_file"])
        transport["auth"] = sec
    if net.tls_on:
        try:
            transport.setdefault("link", {}).update(tls_link_section(Path(net.tls.dir), me))
        except UserError:
            if dict_file is not None:
                dict_file.unlink(missing_ok=True)
            raise
        if net.tls.access_control:
            conf["access_control"] = acl()
    return dict_file


def agent_session_config(net: NetworkConfig, i: int, neighbours: tuple[int, ...],
                         dictionary_dir: Path | None = None,
                         max_message_size: int | None = None) -> tuple[dict, Path | None]:
    """Agent i listens on its endpoint and connects to its lower-index neighbours and the env server;
    max_message_size: see _base.

    Returns (config dict, dictionary file to delete once the session is open, or None).
    """
    connect = [net.agents[j] for j in neighbours if j < i] + [net.env_server]
    conf = _base([net.agent_listen(i)], connect, bool(net.lowlatency), max_message_size)
    dict_file = _secure(conf, net, agent_principal(i), [agent_principal(j) for j in neighbours], dictionary_dir,
                        lambda: agent_access_control(net.run_id, i, tuple(neighbours)))
    return conf, dict_file


def env_session_config(net: NetworkConfig, dictionary_dir: Path | None = None,
                       max_message_size: int | None = None) -> tuple[dict, Path | None]:
    """The env server only listens; every agent connects to it. max_message_size: see _base."""
    conf = _base([net.env_listen], [], bool(net.lowlatency), max_message_size)
    n = len(net.agents)
    dict_file = _secure(conf, net, ENV_PRINCIPAL, [agent_principal(i) for i in range(n)], dictionary_dir,
                        lambda: env_access_control(net.run_id, n))
    return conf, dict_file


def open_session(conf: dict, dict_file: Path | None = None):
    """Open a Zenoh session from a config dict; the dictionary file is removed once it has been read."""
    import zenoh

    try:
        return zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
    finally:
        if dict_file is not None:
            try:
                dict_file.unlink()
            except OSError:
                pass
