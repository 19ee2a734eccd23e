"""Each process's Zenoh session: its configuration (endpoints, transport, usrpwd, mutual TLS), the access-control
rules by certificate common name, and opening it (docs/PROTOCOL.md, "Sessions", "Security").
"""

from __future__ import annotations

import json
import os
import secrets
from pathlib import Path

from . import keys as K
from .config import UserError
from .netmodels import ENV_PRINCIPAL, NetworkConfig, agent_principal
from .tls import CA_FILE, cert_file, key_file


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
