"""The network section of a run config and the env spec as pydantic models (docs/PROTOCOL.md).

`NetworkConfig`: the run id, every process's listen endpoint, the deadlines (`Deadlines`), usrpwd authentication
(`UsrPwdAuth`) and optional mutual TLS (`TlsConfig`); `EnvSpecModel`: the sizes an agent needs of the
environment. The run-config file that holds them: agent_node.runtime.runconfig; the Zenoh sessions built from
them: agent_node.runtime.sessions.
"""

from __future__ import annotations

import re
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from momarl.coordinator_free.agent import EnvSpec

from .tls import endpoint_host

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
