"""The key expressions of a run (docs/PROTOCOL.md, "Keys"): every message kind's key, the subscriptions, the
liveliness tokens, and their parsing. The only place that knows the layout: the protocol (runtime.protocol) and the
access-control rules (runtime.sessions) both build their keys here.

  nb    momarl/<run>/link/<src>/<dst>/nb   agent src -> agent dst
  act   momarl/<run>/env/<i>/act           agent i -> env server
  obs   momarl/<run>/env/<i>/obs           env server -> agent i

An index may be "*" (a Zenoh wildcard chunk) where a subscription or an access-control rule names every sender.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

ROOT = "momarl"
KINDS = ("nb", "act", "obs")
LIVE_STATES = ("alive", "ready", "done")

Index = int | Literal["*"]


def run_keys(run: str) -> str:
    """Every key of the run (the liveliness subscription; an access-control rule for liveliness subscriptions)."""
    return f"{ROOT}/{run}/**"


def link_key(run: str, src: Index, dst: Index) -> str:
    return f"{ROOT}/{run}/link/{src}/{dst}/nb"


def link_sub_key(run: str, dst: int) -> str:
    """What agent dst subscribes to: every link towards it (a non-neighbour sender is rejected)."""
    return link_key(run, "*", dst)


def act_key(run: str, i: Index) -> str:
    return f"{ROOT}/{run}/env/{i}/act"


def act_sub_key(run: str) -> str:
    return act_key(run, "*")


def obs_key(run: str, i: Index) -> str:
    return f"{ROOT}/{run}/env/{i}/obs"


def liveliness_sub_key(run: str) -> str:
    return run_keys(run)


@dataclass(frozen=True)
class LiveToken:
    """A liveliness token of the run (docs/PROTOCOL.md, "Liveliness"), built by `live_key`, read by `parse_live_key`:

    alive/env, alive/agent/<i>      the process is up (an agent's first process: from iteration 1)
    alive/agent/<i>/from/<t>        a restarted agent i, taking part again from iteration t
    alive/env/from/<t>/restart/<k>  the env server's k-th restart (k >= 1): every agent redoes iteration t from its
                                    state after t - 1 (docs/PROTOCOL.md, "Crash and restart")
    ready/agent/<i>                 agent i sees its neighbours and the env server (the start barrier)
    done/env, done/agent/<i>        the process has sent everything it had to send (end of run)
    """

    state: Literal["alive", "ready", "done"]
    agent: int | None  # None: the env server
    t_from: int = 1
    restart: int = 0  # the env server's restarts (0: its first process)

    @property
    def name(self) -> str:
        return _who(self.agent)


def _who(agent: int | None) -> str:
    return "env" if agent is None else f"agent/{agent}"


def live_key(run: str, state: str, agent: int | None = None, t_from: int = 1, restart: int = 0) -> str:
    if restart:
        if agent is not None or state != "alive":
            raise ValueError("only the env server's alive token names a restart")
        return f"{ROOT}/{run}/alive/env/from/{t_from}/restart/{restart}"
    tail = f"/from/{t_from}" if t_from != 1 else ""
    return f"{ROOT}/{run}/{state}/{_who(agent)}{tail}"


def token_keys(run: str, agent: int | None) -> list[str]:
    """Key expressions covering every liveliness token one process may declare (agent None: the env server): alive
    (with /from/<t> and the env server's /restart/<k>), ready (agents only), done."""
    who = _who(agent)
    keys = [f"{ROOT}/{run}/alive/{who}/**", f"{ROOT}/{run}/done/{who}"]
    return keys + ([f"{ROOT}/{run}/ready/{who}"] if agent is not None else [])


def parse_live_key(key: str, run: str) -> LiveToken | None:
    """The inverse of live_key; None for any other key."""
    parts = key.split("/")
    if len(parts) < 4 or parts[0] != ROOT or parts[1] != run or parts[2] not in LIVE_STATES:
        return None
    state, rest = parts[2], parts[3:]
    if rest == ["env"]:
        return LiveToken(state, None) if state != "ready" else None
    try:
        if len(rest) == 5 and rest[0] == "env" and rest[1] == "from" and rest[3] == "restart" and state == "alive":
            t_from, restart = int(rest[2]), int(rest[4])
            return LiveToken(state, None, t_from, restart) if t_from >= 1 and restart >= 1 else None
        if len(rest) == 2 and rest[0] == "agent":
            return LiveToken(state, int(rest[1]))
        if len(rest) == 4 and rest[0] == "agent" and rest[2] == "from" and state == "alive":
            return LiveToken(state, int(rest[1]), int(rest[3]))
    except ValueError:
        return None
    return None


def key_kind(key: str, run: str) -> str | None:
    """"nb", "act" or "obs" for a message key of this run (see the key builders above), None for anything else."""
    parts = key.split("/")
    if len(parts) == 6 and parts[0] == ROOT and parts[1] == run and parts[2] == "link" and parts[5] == "nb":
        return "nb"
    if len(parts) == 5 and parts[0] == ROOT and parts[1] == run and parts[2] == "env" and parts[4] in ("act", "obs"):
        return parts[4]
    return None


def parse_link_key(key: str, run: str) -> tuple[int, int] | None:
    """(src, dst) of a link key of this run, else None."""
    parts = key.split("/")
    if len(parts) != 6 or parts[0] != ROOT or parts[1] != run or parts[2] != "link" or parts[5] != "nb":
        return None
    try:
        return int(parts[3]), int(parts[4])
    except ValueError:
        return None


def parse_env_key(key: str, run: str, suffix: str) -> int | None:
    """The agent of an env key of this run ending in suffix ("act" or "obs"), else None."""
    parts = key.split("/")
    if len(parts) != 5 or parts[0] != ROOT or parts[1] != run or parts[2] != "env" or parts[4] != suffix:
        return None
    try:
        return int(parts[3])
    except ValueError:
        return None
