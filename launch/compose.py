"""`momarl compose`: a docker-compose file that runs the multi-process training as containers.

    momarl compose [train flags] [--image IMG] [--output docker-compose.yml] [--config-dir compose]
                   [--runs-dir runs] [--network-mode auto|per-link|shared] [--max-networks 30] ...
    docker-compose up            # (or `docker compose up`) next to the written file

It writes the compose file and, in the config folder next to it, run_config.json (the RunConfig plus the
`network` section every process reads, see docs/PROTOCOL.md); both are deterministic for a given command
line and hold no secret: the `prepare` service generates the run's passwords (usrpwd, on unless
`--insecure`) and, with `--tls`, the run CA and certificates into the run directory at `docker-compose up`
(`python -m momarl.agent_node.provision`). The top-level docker-compose.yml and compose/run_config.json
of this repository are exactly its output for the defaults (the paper's setting: N = 10 on a ring).

Services (all from one image, momarl:latest by default; entry point `momarl`):
  prepare      one-shot, root: creates <runs>/<run name> owned by the runs folder's owner (uid 1000, the image's
               user, if that is root), copies the run config (and an edges file) into it, generates passwords
               and certificates there;
               a run directory that already holds a run is refused: prepare writes the reason to
               <run name>/up_refused.txt and exits 0, every other service prints it and starts nothing
               (docker-compose v1 shows the output of `up` only when every dependency succeeded)
  env-server   `momarl env-server`, hostname env-server
  agent-<i>    `momarl agent --agent i`, hostname agent-<i>, one per agent
  finalize     one-shot, after every other service exited 0 (depends_on: service_completed_successfully):
               `momarl finalize` -> metrics.jsonl, net_metrics.jsonl, policy.npz, summary.json; prints the
               run directory as the host sees it (relative to the compose file's folder)
The other services start as root only to take on the run directory's owner (setpriv) before anything else
they write, so every file of a run belongs to whoever owns the runs folder.
Every process listens on tcp/0.0.0.0:7447 (tls/ with --tls) in its own container and is reached as
tcp/<service>:7447 through Docker's DNS; with --tls the certificate of a service names it (SAN = the service
name, CN = agent-<i> or env).

Networks (the graph, enforced by Docker):
  per-link   one internal bridge network per graph edge (edge-<i>-<j>) and one per agent-env link (env-<i>):
             agent i shares a network only with its graph neighbours and with the env server, so it cannot
             resolve or reach any other agent; needs |E| + N networks.
  shared     one internal network for all; Zenoh usrpwd authentication (on in both modes unless --insecure)
             enforces neighbour-only links instead (a non-neighbour's link is refused at set-up).
  auto       per-link if |E| + N <= --max-networks, else shared, with a warning.
Docker's default address pools give 30 bridge networks besides the default bridge (172.18-31.0.0/16 and
16 x 192.168.0.0/20; measured in docs/DOCKER.md), shared with every other network on the engine;
`--max-networks` tells the generator about an engine configured with larger `default-address-pools`.

`--swarm` writes a Docker Swarm stack file instead (docker-stack.yml by default) for
`docker stack deploy --resolve-image never -c docker-stack.yml <stack>`: the same services, networks (overlay,
internal) and run config, with `deploy.restart_policy` (default on-failure, 3 attempts; prepare and finalize:
none) and none of the keys `docker stack deploy` ignores (depends_on, restart, network_mode, container_name,
build). Swarm has no depends_on, so every service starts at once and its entrypoint waits for prepare's
`.prepared` marker in the run directory; a process records its service's ID (`{{.Service.ID}}`) in
`.services/<service>`, so a task that swarm restarts in the same deployment starts again (and restores its
checkpoint), while a later deployment on a run directory that holds a run starts nothing and says why; finalize
waits until every process has left its results. The one-shot services get an internal network of their own
(swarm has no network_mode: none). `--constraint GROUP=EXPR` places groups of services on nodes
(deploy.placement.constraints); every task records its node in .services/tasks/, and finalize writes placement.json
(where every task ran, restarts included). docs/DOCKER.md, "Swarm" and "Several nodes".
"""

from __future__ import annotations

import argparse
import json
import re
import shlex
import sys
import textwrap
from dataclasses import dataclass, field
from pathlib import Path

from momarl.agent_node.runtime.config import RunConfig, UserError, build_graph_from_config, fault_tags, make_folder
from momarl.agent_node.runtime.netmodels import (
    INSECURE_WARNING,
    RUN_ID,
    Deadlines,
    NetworkConfig,
    TlsConfig,
    UsrPwdAuth,
)
from momarl.agent_node.runtime.runconfig import write_run_config
from momarl.agent_node.runtime.rundir import (
    CLAIMS_DIR,
    EDGES_FILE,
    PREPARED_FILE,
    REFUSED_FILE,
    RUN_CONFIG_FILE,
    TASKS_SUBDIR,
    TLS_DIR,
    RunDir,
)
from momarl.coordinator_free.graph import Graph
from momarl.env_server.factory import build_env, env_spec_of

from .flags import add_deadline_flags, add_train_flags, deadlines_from_args, load_run_config

DEFAULT_IMAGE = "momarl:latest"
DEFAULT_MAX_NETWORKS = 30  # Docker's default address pools minus the default bridge (docs/DOCKER.md)
PORT = 7447
CONTAINER_RUNS = "/home/momarl/runs"  # the image's user's home (Dockerfile)
CONTAINER_CONFIG = "/etc/momarl"
IMAGE_UID = 1000  # the image's user: the run's owner when the runs folder is root's
NETWORK_MODES = ("auto", "per-link", "shared")
RESTART_POLICIES = ("no", "on-failure", "unless-stopped", "always")
# --swarm
STACK_VERSION = "3.8"  # the compose-file v3 format `docker stack deploy` reads
DEFAULT_STACK_FILE = "docker-stack.yml"
DEFAULT_STACK_NAME = "momarl"
SWARM_DEFAULT_RESTART = "on-failure:3"
SWARM_MAX_NETWORKS = 65535  # swarm's default address pool 10.0.0.0/8 in /24 subnets, less the ingress network's
SHARED_NETWORK = "momarl"  # --network-mode shared: the one network of every process
ONESHOT_NETWORK = "oneshot"  # swarm: prepare's and finalize's network (no network_mode: none in swarm)
SWARM_WAIT_S = 600  # a swarm service waits this long for prepare, then exits 3 (its restart policy decides)
PLACEMENT_GROUPS = ("all", "agents", "processes")  # --constraint groups besides a service's own name
# swarm templates filled in per task: each task records where it ran (finalize assembles placement.json)
TASK_ENV = {"MOMARL_SERVICE_ID": "{{.Service.ID}}", "MOMARL_TASK_ID": "{{.Task.ID}}",
            "MOMARL_NODE": "{{.Node.Hostname}}", "MOMARL_NODE_ID": "{{.Node.ID}}"}
_CONSTRAINT = re.compile(r"^\s*[A-Za-z][A-Za-z0-9_.-]*\s*(==|!=)\s*\S.*$")
# sh: the owner (uid:gid) every file of the run gets, from the runs folder (after prepare's adoption of a root one)
_RUN_OWNER = (f"o=\"$(stat -c %u:%g {CONTAINER_RUNS})\"; "
              f"if [ \"${{o%%:*}}\" = 0 ]; then o={IMAGE_UID}:{IMAGE_UID}; fi")


def _as_run_owner(command: str) -> str:
    """sh: exec `command` as the owner of the run directory $d (prepared), not as root: a service starts as root
    only so that it can take on an owner the image does not know. HOME: one that owner may write (matplotlib)."""
    return (f"u=\"$(stat -c %u:%g \"$d\")\"; export HOME=/tmp; "
            f"exec setpriv --reuid=\"${{u%:*}}\" --regid=\"${{u#*:}}\" --clear-groups {command}")


@dataclass
class ComposeOptions:
    run: RunConfig
    image: str = DEFAULT_IMAGE
    output: Path | None = None
    """The file to write; None: docker-compose.yml (docker-stack.yml with swarm)."""
    config_dir: Path = Path("compose")
    """Folder of run_config.json; relative: to the compose file's folder (as every path in a compose file)."""
    runs_dir: Path = Path("runs")
    """Host folder of run directories, mounted at /home/momarl/runs; relative: to the compose file's folder."""
    network_mode: str = "auto"
    max_networks: int | None = None
    """Networks the engine can create; None: DEFAULT_MAX_NETWORKS (bridge pools), SWARM_MAX_NETWORKS with swarm."""
    auth: bool | None = None
    """usrpwd authentication; None: on (secure by default); False: off (`--insecure`, `--no-auth`)."""
    tls: bool = False
    """Mutual TLS + access control (`--tls`): certificates generated by the prepare service."""
    deadlines: Deadlines = field(default_factory=Deadlines)
    eval_episodes: int = 500
    restart: str | None = None
    """Restart policy of the env-server and agent services; None: "no" (SWARM_DEFAULT_RESTART with swarm)."""
    swarm: bool = False
    """A Docker Swarm stack file for `docker stack deploy` instead of a docker-compose file."""
    constraints: list[tuple[str, str]] = field(default_factory=list)
    """swarm: (group, placement constraint) pairs (`--constraint GROUP=EXPR`): deploy.placement.constraints of the
    group's services; groups: PLACEMENT_GROUPS or a service name (agent-<i>, env-server, prepare, finalize)."""

    def __post_init__(self):
        if self.output is None:
            self.output = Path(DEFAULT_STACK_FILE if self.swarm else "docker-compose.yml")
        if self.max_networks is None:
            self.max_networks = SWARM_MAX_NETWORKS if self.swarm else DEFAULT_MAX_NETWORKS
        if self.restart is None:
            self.restart = SWARM_DEFAULT_RESTART if self.swarm else "no"


@dataclass
class ComposeResult:
    compose_file: Path
    run_config: Path
    network_mode: str
    networks: int
    services: int
    run_name: str
    warnings: list[str]
    swarm: bool = False


def default_run_name(cfg: RunConfig) -> str:
    """As a run's default name (RunConfig.resolved_run_name) with the fault words, '.' as 'p' (a Zenoh run id)."""
    e, p = cfg.env, cfg.params
    tags = "".join(f"-{t.replace('.', 'p')}" for t in fault_tags(cfg.faults, cfg.seed))
    return f"compose-N{e.n_agents}-{e.graph}-k{p.kappa}-T{p.iterations}{tags}-s{cfg.seed}"


def _mount_path(p: Path) -> str:
    """A bind-mount source as compose wants it: absolute, or ./relative to the compose file's folder."""
    s = p.as_posix()
    if p.is_absolute() or s.startswith("./") or s.startswith("../"):
        return s
    return "./" + s


# ----------------------------------------------------------------------------- YAML (a small, fixed subset)
def _scalar(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    return json.dumps(str(v))  # a JSON string is a YAML double-quoted scalar


def _key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z_][A-Za-z0-9_.-]*", k) else json.dumps(k)


def to_yaml(obj, indent: int = 0) -> list[str]:
    """Block-style YAML for dicts, lists and scalars; multi-line strings as literal blocks."""
    pad = "  " * indent
    out: list[str] = []
    if isinstance(obj, dict):
        for k, v in obj.items():
            if isinstance(v, list) and v and to_yaml(v)[0].startswith("["):
                out.append(f"{pad}{_key(k)}: {to_yaml(v)[0]}")
            elif isinstance(v, dict | list) and v:
                out.append(f"{pad}{_key(k)}:")
                out += to_yaml(v, indent + 1)
            elif isinstance(v, dict | list):
                out.append(f"{pad}{_key(k)}: {'{}' if isinstance(v, dict) else '[]'}")
            elif isinstance(v, str) and "\n" in v:
                out.append(f"{pad}{_key(k)}: |-")
                out += [f"{pad}  {ln}" if ln else "" for ln in v.split("\n")]
            else:
                out.append(f"{pad}{_key(k)}: {_scalar(v)}")
    elif isinstance(obj, list):
        if all(not isinstance(v, dict | list) and not (isinstance(v, str) and "\n" in v) for v in obj):
            return [pad + "[" + ", ".join(_scalar(v) for v in obj) + "]"]  # flow style for scalars
        for v in obj:
            if isinstance(v, dict | list) and v:
                inner = to_yaml(v, indent + 1)
                out.append(f"{pad}- {inner[0].lstrip()}")
                out += inner[1:]
            elif isinstance(v, str) and "\n" in v:
                out.append(f"{pad}- |-")
                out += [f"{pad}  {ln}" if ln else "" for ln in v.split("\n")]
            else:
                out.append(f"{pad}- {_scalar(v)}")
    else:
        out.append(pad + _scalar(obj))
    return out


# ----------------------------------------------------------------------------- the compose file
def plan_networks(graph, mode: str, max_networks: int, swarm: bool = False) -> tuple[str, list[str]]:
    """-> (per-link or shared, warnings). Raises UserError for per-link above the limit."""
    need = len(graph.edges) + graph.n
    pools = (f"swarm's default address pool allows {SWARM_MAX_NETWORKS}" if swarm
             else f"Docker's default address pools allow {DEFAULT_MAX_NETWORKS}")
    if mode == "per-link" and need > max_networks:
        raise UserError(
            f"--network-mode per-link needs {need} networks ({len(graph.edges)} edges + {graph.n} agent-env links) "
            f"but --max-networks is {max_networks} ({pools}); use "
            "--network-mode shared "
            "(one network, usrpwd authentication refuses non-neighbours) or configure larger "
            "default-address-pools in the engine and pass --max-networks")
    if mode == "auto":
        if need <= max_networks:
            return "per-link", []
        return "shared", [
            f"{len(graph.edges)} edges + {graph.n} agent-env links need {need} networks, more than --max-networks "
            f"{max_networks} ({pools}): using ONE shared network, "
            "on which every container can reach every other; Zenoh usrpwd authentication (random passwords in the "
            "run config) enforces the neighbour-only links instead"]
    return mode, []


def _prepare_script(run_name: str, extra_files: list[str], provision: bool = False,
                    host_dir: str | None = None, swarm: bool = False) -> str:
    """host_dir: the run directory as the host names it (in the refusal). swarm: also the claims folder and, last,
    the marker the other services wait for (they have no depends_on)."""
    d = f"{CONTAINER_RUNS}/{run_name}"
    this, kind = ("deployment", "stack") if swarm else ("up", "compose")
    copies = [f"cp {CONTAINER_CONFIG}/{RUN_CONFIG_FILE} \"$d/{RUN_CONFIG_FILE}\""]
    copies += [f"cp {CONTAINER_CONFIG}/{f} \"$d/{f}\"" for f in extra_files]
    return "\n".join([
        "set -eu",
        f"d={d}",
        f"m=\"$d/{REFUSED_FILE}\"",
        "if [ -d \"$d\" ] && [ -n \"$(ls -A \"$d\")\" ]; then",
        "  # refused: the other services print the reason and start nothing (v1 shows `up`'s output only if prepare"
        " exits 0)",
        f"  echo \"the run directory {host_dir or run_name} already holds a run (this {this} at $(date -u +%FT%TZ) "
        f"started nothing): move it away, or generate the {kind} file with another --run-name\" > \"$m\"",
        f"  {_RUN_OWNER}; chown \"$o\" \"$m\"",
        "  echo \"prepare: $(cat \"$m\")\" >&2",
        "  exit 0",
        "fi",
        "mkdir -p \"$d\"",
        *copies,
        *([f"python -m momarl.agent_node.provision \"$d/{RUN_CONFIG_FILE}\""] if provision else []),
        *([f"mkdir \"$d/{CLAIMS_DIR}\"", *_task_record("prepare")] if swarm else []),
        "# the runs folder keeps its owner; one the engine created for the bind mount (root's) gets the owner of the",
        "# config folder (whoever cloned or generated these files); the run belongs to the runs folder's owner",
        f"if [ \"$(stat -c %u {CONTAINER_RUNS})\" = 0 ] && [ \"$(stat -c %u {CONTAINER_CONFIG})\" != 0 ]; then",
        f"  chown \"$(stat -c %u:%g {CONTAINER_CONFIG})\" {CONTAINER_RUNS}",
        "fi",
        _RUN_OWNER,
        "chown -R \"$o\" \"$d\"",
        f"chmod 0600 \"$d/{RUN_CONFIG_FILE}\"",
        *([f"touch \"$d/{PREPARED_FILE}\"", f"chown \"$o\" \"$d/{PREPARED_FILE}\""] if swarm else []),
        "echo \"prepare: $d ready\"",
    ])


def _guard(run_name: str, finalize: bool = False) -> list[str]:
    """The entrypoint of a service after prepare: `momarl <command>`, unless prepare refused this `up` (then print
    its reason: a process exits 0 so that finalize, which exits 2, still runs and v1 shows the output)."""
    say = ("echo \"not finalized: $(cat \"$m\")\" >&2; exit 2" if finalize
           else "echo \"not started: $(cat \"$m\")\"; exit 0")
    script = (f"d={CONTAINER_RUNS}/{run_name}; m=\"$d/{REFUSED_FILE}\"; if [ -e \"$m\" ]; then {say}; fi; "
              + _as_run_owner("momarl \"$@\""))
    return ["sh", "-c", script.replace("$", "$$"), "momarl"]


def _task_record(service: str) -> list[str]:
    """sh lines (after $d is set and the claims folder exists): this task's record in .services/tasks/<task ID>.json
    (a file per task, written by temp file + rename: no two hosts append to one file on shared storage)."""
    tasks = f"$d/{CLAIMS_DIR}/{TASKS_SUBDIR}"
    rec = (f'{{"service": "{service}", "task": "%s", "node": "%s", "node_id": "%s", "service_id": "%s", '
           '"started": "%s"}\\n')
    return [
        "if [ -n \"${MOMARL_TASK_ID:-}\" ]; then",  # (unset outside swarm)
        f"  mkdir -p \"{tasks}\"",
        f"  printf '{rec}' \"$MOMARL_TASK_ID\" \"${{MOMARL_NODE:-}}\" \"${{MOMARL_NODE_ID:-}}\" "
        f"\"${{MOMARL_SERVICE_ID:-}}\" \"$(date -u +%FT%T.%NZ)\" > \"{tasks}/.$MOMARL_TASK_ID.tmp\"",
        f"  mv \"{tasks}/.$MOMARL_TASK_ID.tmp\" \"{tasks}/$MOMARL_TASK_ID.json\"",
        "fi",
    ]


def _swarm_guard(run_name: str, service: str, n: int | None = None) -> list[str]:
    """The entrypoint of a swarm service (no depends_on): wait for prepare's marker (or its refusal); refuse a run
    directory whose <service> was started by another deployment (another service ID; a task that swarm restarts
    keeps its service's ID); claim it; finalize (n = the number of agents) then waits until every process has left
    its results; `exec momarl "$@"`. The wait runs as root, the rest (from the claim on) as the run's owner: it is
    the script's first argument, run by `sh -c` under setpriv."""
    finalize = n is not None
    d = f"{CONTAINER_RUNS}/{run_name}"
    ticks = int(SWARM_WAIT_S / 0.2)
    refuse = "exit 2" if finalize else "exit 0"
    verb = "not finalized" if finalize else "not started"
    wait = [
        f"d={d}; m=\"$d/{REFUSED_FILE}\"; r=$1; shift; i=0",
        f"while [ ! -e \"$d/{PREPARED_FILE}\" ] && [ ! -e \"$m\" ]; do",
        f"  i=$((i+1)); if [ $i -gt {ticks} ]; then echo \"{verb}: $d was not prepared within {SWARM_WAIT_S} s "
        "(see the prepare service's logs: docker service logs <stack>_prepare)\" >&2; exit 3; fi",
        "  sleep 0.2",
        "done",
        f"if [ -e \"$m\" ]; then echo \"{verb}: $(cat \"$m\")\" >&2; {refuse}; fi",
        _as_run_owner("sh -c \"$r\" momarl \"$@\""),
    ]
    lines = [
        f"d={d}; c=\"$d/{CLAIMS_DIR}/{service}\"",
        "if [ -e \"$c\" ] && [ \"$(cat \"$c\")\" != \"$MOMARL_SERVICE_ID\" ]; then",
        f"  echo \"{verb}: the run directory $d holds a run of another deployment ({service} was service "
        "$(cat \"$c\"), this is $MOMARL_SERVICE_ID): move it away, or generate the stack file with another "
        f"--run-name\" >&2; {refuse}",
        "fi",
        "echo \"$MOMARL_SERVICE_ID\" > \"$c\"",
        *_task_record(service),
    ]
    if finalize:
        files = RunDir(Path(d))
        need = [files.env_summary] + [files.agent_summary("$j"), files.agent_theta("$j")]  # type: ignore[arg-type]
        rel = [p.relative_to(d).as_posix() for p in need]
        lines += [
            "w=0",
            "while :; do",
            f"  k=0; [ -e \"$d/{rel[0]}\" ] && k=1; j=0",
            f"  while [ $j -lt {n} ]; do [ -e \"$d/{rel[1]}\" ] && [ -e \"$d/{rel[2]}\" ] && k=$((k+1)); "
            "j=$((j+1)); done",
            f"  [ $k -eq {n + 1} ] && break",
            f"  [ $((w % 60)) -eq 0 ] && echo \"finalize: waiting for the run to finish ($k of {n + 1} processes "
            "done)\"",
            "  w=$((w+1)); sleep 1",
            "done",
        ]
    lines.append("exec momarl \"$@\"")
    return ["sh", "-c", "\n".join(wait).replace("$", "$$"), "momarl", "\n".join(lines).replace("$", "$$")]


def _swarm_restart_policy(restart: str) -> dict:
    """--restart as swarm's deploy.restart_policy (raises UserError for a policy that restarts a finished one)."""
    if restart == "no":
        return {"condition": "none"}
    m = re.fullmatch(r"on-failure(?::(\d+))?", restart)
    if not m:
        raise UserError(f"--swarm takes --restart no or on-failure[:N] (default {SWARM_DEFAULT_RESTART}); "
                        f"{restart} would start a process again after the run ended")
    return {"condition": "on-failure", "delay": "1s", **({"max_attempts": int(m[1])} if m[1] else {})}


@dataclass
class _Plan:
    """The checked options of one compose file and what follows from them: what its services, networks and header
    are built from."""
    opts: ComposeOptions
    graph: Graph
    run_name: str
    mode: str
    """per-link or shared (plan_networks)."""
    warnings: list[str]
    auth: bool
    restart_policy: dict | None
    """swarm: the processes' deploy.restart_policy."""
    edge_networks: dict[tuple[int, int], str]
    """graph edge -> its network (per-link)."""

    @property
    def n(self) -> int:
        return self.graph.n

    @property
    def swarm(self) -> bool:
        return self.opts.swarm

    @property
    def run_dir(self) -> str:
        """The run directory as the containers see it."""
        return f"{CONTAINER_RUNS}/{self.run_name}"

    @property
    def host_dir(self) -> str:
        """The run directory as the host sees it, relative to the compose file."""
        return f"{_mount_path(self.opts.runs_dir)}/{self.run_name}"

    @property
    def runs_mount(self) -> str:
        return f"{_mount_path(self.opts.runs_dir)}:{CONTAINER_RUNS}"


def build_compose(opts: ComposeOptions) -> tuple[dict, RunConfig, NetworkConfig, ComposeResult, list[str]]:
    """-> (compose dict, run config, network config, result, header comment lines). Raises UserError."""
    plan = _plan(opts)
    run_cfg, extra_files = _container_run_config(plan)
    net = _network_config(plan)
    services = {"prepare": _prepare_service(plan, extra_files, net.secured), **_process_services(plan)}
    services["finalize"] = _finalize_service(plan, after=[s for s in services if s != "prepare"])
    _place(services, opts.constraints, plan.swarm)
    networks = _networks(plan)
    n_networks = len(networks)  # the run's own (not swarm's one-shot network)
    if plan.swarm:
        networks[ONESHOT_NETWORK] = _network_definition(swarm=True)
        compose = {"version": STACK_VERSION, "services": services, "networks": networks}
    else:
        compose = {"services": services, "networks": networks}
    header = _header(plan, n_networks, net.tls_on)
    result = ComposeResult(compose_file=opts.output, run_config=_config_dir(opts) / RUN_CONFIG_FILE,
                           network_mode=plan.mode, networks=n_networks, services=len(services),
                           run_name=plan.run_name, warnings=plan.warnings, swarm=plan.swarm)
    return compose, run_cfg, net, result, header


def _check_options(opts: ComposeOptions) -> None:
    """The checks that need no graph (UserError)."""
    cfg = opts.run
    if cfg.algorithm != "distributed":
        raise UserError("momarl compose runs algorithm = distributed only (use `momarl train` for centralized)")
    if cfg.faults.crashes:
        raise UserError("faults.crashes (scheduled SIGKILL + restart) needs `momarl launch`'s supervisor; with "
                          "compose, crash an agent with `docker kill` and restart it with `docker start` (it resumes "
                          "from its checkpoint), or let --restart on-failure restart crashed processes")
    if opts.network_mode not in NETWORK_MODES:
        raise UserError(f"--network-mode must be one of {', '.join(NETWORK_MODES)}")
    if opts.restart not in RESTART_POLICIES and not re.fullmatch(r"on-failure:\d+", opts.restart):
        raise UserError(f"--restart must be one of {', '.join(RESTART_POLICIES)} or on-failure:N")
    if opts.max_networks < 0:
        raise UserError("--max-networks must be >= 0")
    if opts.eval_episodes < 1:
        raise UserError("--eval-episodes must be >= 1")


def _plan(opts: ComposeOptions) -> _Plan:
    """Checks the options (UserError) and settles the run name, the networks and the authentication."""
    _check_options(opts)
    graph = build_graph_from_config(opts.run.env)  # also reads an edges file
    run_name = opts.run.run_name or default_run_name(opts.run)
    if not RUN_ID.match(run_name):
        raise UserError(f"--run-name must match {RUN_ID.pattern} for a compose run, got {run_name!r}")
    restart_policy = _swarm_restart_policy(opts.restart) if opts.swarm else None
    mode, warnings = plan_networks(graph, opts.network_mode, opts.max_networks, opts.swarm)
    auth = opts.auth if opts.auth is not None else True
    if opts.tls and not auth:
        raise UserError("--tls keeps usrpwd on; it cannot be combined with --insecure or --no-auth")
    if mode == "shared" and not auth:
        warnings.append("no authentication on a shared network: nothing restricts links to graph neighbours (every "
                        "agent can open a session to every other)")
    elif not auth:
        warnings.append("no authentication: any container attached to one of the run's networks can read the "
                        "messages on it and send its own")
    return _Plan(opts=opts, graph=graph, run_name=run_name, mode=mode, warnings=warnings, auth=auth,
                 restart_policy=restart_policy, edge_networks={(a, b): f"edge-{a}-{b}" for a, b in graph.edges})


def _container_run_config(plan: _Plan) -> tuple[RunConfig, list[str]]:
    """-> (the run config the containers read, with paths as they see them; the files prepare copies beside it)."""
    cfg = plan.opts.run
    extra_files = []
    env_over = {}
    if cfg.env.graph == "edges":
        extra_files.append(EDGES_FILE)
        env_over["edges_file"] = Path(f"{plan.run_dir}/{EDGES_FILE}")
    run_cfg = cfg.model_copy(update={"out": Path(CONTAINER_RUNS), "run_name": plan.run_name, "progress": False,
                                     "env": cfg.env.model_copy(update=env_over)})
    return run_cfg, extra_files


def _network_config(plan: _Plan) -> NetworkConfig:
    """The `network` section of the run config: every process listens on PORT and is reached by its service name.
    No secret: the prepare service fills in passwords and certificates (provision)."""
    n, opts = plan.n, plan.opts
    proto = "tls" if opts.tls else "tcp"
    return NetworkConfig(run_id=plan.run_name, agents=[f"{proto}/agent-{i}:{PORT}" for i in range(n)],
                         env_server=f"{proto}/env-server:{PORT}", agents_listen=[f"{proto}/0.0.0.0:{PORT}"] * n,
                         env_server_listen=f"{proto}/0.0.0.0:{PORT}", deadlines=opts.deadlines,
                         auth=UsrPwdAuth() if plan.auth else None,
                         tls=TlsConfig(dir=f"{plan.run_dir}/{TLS_DIR}") if opts.tls else None)


def _oneshot_options(swarm: bool) -> dict:
    """prepare's and finalize's network and (swarm) restart policy: they run once and reach no one."""
    if swarm:
        return {"networks": [ONESHOT_NETWORK], "deploy": {"restart_policy": {"condition": "none"}}}
    return {"network_mode": "none"}


def _prepare_service(plan: _Plan, extra_files: list[str], provision: bool) -> dict:
    opts = plan.opts
    script = _prepare_script(plan.run_name, extra_files, provision, plan.host_dir, plan.swarm)
    return {"image": opts.image, "user": "0:0", "entrypoint": ["sh", "-c"],
            **({"environment": dict(TASK_ENV)} if plan.swarm else {}),
            "command": [script.replace("$", "$$")],  # compose interpolates $VAR: $$ is a literal $
            **_oneshot_options(plan.swarm),
            "volumes": [f"{_mount_path(opts.config_dir)}:{CONTAINER_CONFIG}:ro", plan.runs_mount]}


def _process_service(plan: _Plan, host: str, command: list[str], networks: list[str]) -> dict:
    """The service of the env server or of an agent (hostname = service name)."""
    opts = plan.opts
    if plan.swarm:
        return {"image": opts.image, "user": "0:0", "hostname": host, "entrypoint": _swarm_guard(plan.run_name, host),
                "command": command, "environment": dict(TASK_ENV), "volumes": [plan.runs_mount],
                "networks": networks, "deploy": {"restart_policy": plan.restart_policy}}
    s = {"image": opts.image, "user": "0:0", "hostname": host, "entrypoint": _guard(plan.run_name),
         "command": command, "volumes": [plan.runs_mount], "networks": networks,
         "depends_on": {"prepare": {"condition": "service_completed_successfully"}}}
    if opts.restart != "no":
        s["restart"] = opts.restart
    return s


def _process_services(plan: _Plan) -> dict[str, dict]:
    """env-server and agent-<i>, on their networks: per-link, agent i's graph edges and its link to the env
    server (env-<i>), the env server's N links; shared, the one network."""
    rc = f"{plan.run_dir}/{RUN_CONFIG_FILE}"
    per_link = plan.mode == "per-link"
    env_networks = [f"env-{i}" for i in range(plan.n)] if per_link else [SHARED_NETWORK]
    services = {"env-server": _process_service(plan, "env-server", ["env-server", "--run-config", rc], env_networks)}
    for i in range(plan.n):
        nets = ([plan.edge_networks[(min(i, j), max(i, j))] for j in plan.graph.neighbours(i)] + [f"env-{i}"]
                if per_link else [SHARED_NETWORK])
        services[f"agent-{i}"] = _process_service(plan, f"agent-{i}", ["agent", "--run-config", rc, "--agent", str(i)],
                                                  nets)
    return services


def _finalize_service(plan: _Plan, after: list[str]) -> dict:
    """after: the services finalize waits for (compose: depends_on; swarm: its entrypoint waits for their files)."""
    opts = plan.opts
    command = ["finalize", plan.run_dir, "--eval-episodes", str(opts.eval_episodes), "--host-path", plan.host_dir]
    if plan.swarm:
        return {"image": opts.image, "user": "0:0", "entrypoint": _swarm_guard(plan.run_name, "finalize", plan.n),
                "command": command, "environment": dict(TASK_ENV), "volumes": [plan.runs_mount],
                **_oneshot_options(swarm=True)}
    return {"image": opts.image, "user": "0:0", "entrypoint": _guard(plan.run_name, finalize=True), "command": command,
            "network_mode": "none", "volumes": [plan.runs_mount],
            "depends_on": {s: {"condition": "service_completed_successfully"} for s in after}}


def _network_definition(swarm: bool) -> dict:
    return {"driver": "overlay", "internal": True} if swarm else {"internal": True}


def _networks(plan: _Plan) -> dict[str, dict]:
    """The run's networks: per-link, one per graph edge and one per agent-env link; shared, one for all."""
    if plan.mode != "per-link":
        return {SHARED_NETWORK: _network_definition(plan.swarm)}
    names = [*plan.edge_networks.values(), *(f"env-{i}" for i in range(plan.n))]
    return {name: _network_definition(plan.swarm) for name in names}


def _header(plan: _Plan, n_networks: int, tls_on: bool) -> list[str]:
    """The compose file's header comment: what it runs, its networks and security, and how to run it."""
    opts, cfg = plan.opts, plan.opts.run
    header = [
        "Generated by `momarl compose` (launch/compose.py); regenerate it rather than edit it.",
        f"Distributed training: {plan.n} agents, graph {cfg.env.graph}, kappa {cfg.params.kappa}, "
        f"{cfg.params.iterations} iterations, seed {cfg.seed}, as containers of {opts.image}.",
    ]
    if plan.swarm:
        header.append("Docker Swarm stack file (`momarl compose --swarm`): overlay networks, deploy.restart_policy "
                      f"({opts.restart}), no depends_on (every service waits for prepare's marker in the run "
                      "directory).")
    if plan.mode == "per-link":
        header.append(f"Networks: one per graph edge and one per agent-env link ({n_networks}), so an agent "
                      "container can reach only its graph neighbours and the env server"
                      + (f"; prepare and finalize have one of their own ({ONESHOT_NETWORK})." if plan.swarm else "."))
    else:
        header += [f"WARNING: {w}." for w in plan.warnings if "shared network" in w] or [
            "Networks: one shared network; Zenoh usrpwd authentication enforces neighbour-only links."]
    return header + _header_security(plan, tls_on) + _header_how_to_run(plan)


def _header_security(plan: _Plan, tls_on: bool) -> list[str]:
    if tls_on:
        return ["Security: mutual TLS (tls/ links only) with Zenoh access control per certificate, and usrpwd; the "
                "prepare service generates the run CA, the certificates and the passwords into the run directory."]
    if plan.auth:
        return ["Security: Zenoh usrpwd authentication (a process accepts links from its graph neighbours only); "
                "the prepare service generates the passwords into the run directory. Messages travel in clear text: "
                "use --tls across hosts."]
    return [f"WARNING: {w}." for w in plan.warnings if "shared network" not in w]


def _header_how_to_run(plan: _Plan) -> list[str]:
    if plan.swarm:
        f = Path(plan.opts.output).name
        return [
            f"Run:      docker/build-image.sh && docker swarm init && docker stack deploy --resolve-image never -c {f} "
            f"{DEFAULT_STACK_NAME}     (on a manager node, in this folder)",
            f"Progress: docker service logs -f {DEFAULT_STACK_NAME}_env-server",
            f"Results:  {plan.host_dir}/ (metrics.jsonl, policy.npz, summary.json) once the finalize service has "
            f"completed; `docker stack rm {DEFAULT_STACK_NAME}` afterwards. Several nodes: the runs folder shared "
            "at the same path on every node, the image in a registry (docs/DOCKER.md, \"Swarm\").",
        ]
    return [
        "Run:      docker/build-image.sh && docker-compose up     (or `docker compose up`)",
        "Progress: docker-compose logs -f env-server     (a line every few seconds)",
        f"Results:  {plan.host_dir}/ (metrics.jsonl, policy.npz, summary.json); `docker-compose down` afterwards. A "
        "second `up` starts nothing while that directory holds a run, and says so.",
    ]


def _place(services: dict, constraints: list[tuple[str, str]], swarm: bool) -> None:
    """--constraint GROUP=EXPR as deploy.placement.constraints (several on one service: all must hold)."""
    if constraints and not swarm:
        raise UserError("--constraint places the services of a swarm stack: it needs --swarm")
    procs = [s for s in services if s not in ("prepare", "finalize")]
    groups = {"all": list(services), "processes": procs, "agents": [s for s in procs if s.startswith("agent-")]}
    for group, expr in constraints:
        targets = groups.get(group, [group] if group in services else None)
        if targets is None:
            raise UserError(f"--constraint {group}=...: no such service or group (groups: {', '.join(groups)}; "
                            f"services: prepare, env-server, agent-0 .. agent-{len(groups['agents']) - 1}, finalize)")
        if not _CONSTRAINT.match(expr):
            raise UserError(f"--constraint {group}={expr}: a placement constraint is ATTRIBUTE==VALUE or "
                            "ATTRIBUTE!=VALUE (e.g. node.role==worker, node.labels.momarl==agents)")
        for t in targets:  # (copies: no other service's deploy changes with this one's)
            deploy = services[t]["deploy"] = dict(services[t].get("deploy", {}))
            place = deploy["placement"] = dict(deploy.get("placement", {}))
            place["constraints"] = [*place.get("constraints", []), expr.strip()]


def _config_dir(opts: ComposeOptions) -> Path:
    d = Path(opts.config_dir)
    return d if d.is_absolute() else Path(opts.output).parent / d


def render(compose: dict, header: list[str]) -> str:
    lines = [w for ln in header for w in textwrap.wrap(ln, 110, subsequent_indent="  ", break_on_hyphens=False)]
    return "".join(f"# {ln}\n" for ln in lines) + "\n".join(to_yaml(compose)) + "\n"


def write_compose(opts: ComposeOptions) -> ComposeResult:
    compose, run_cfg, net, result, header = build_compose(opts)
    out = Path(opts.output)
    cdir = _config_dir(opts)
    make_folder(out.parent)
    make_folder(cdir)
    if opts.run.env.graph == "edges":
        (cdir / EDGES_FILE).write_text(Path(opts.run.env.edges_file).read_text())
    write_run_config(cdir / RUN_CONFIG_FILE, run_cfg, net, env_spec_of(build_env(opts.run.env)))
    # nothing secret in it (the prepare service generates the secrets); the checked-in copy is 0644 too
    (cdir / RUN_CONFIG_FILE).chmod(0o644)
    if opts.swarm:  # swarm does not create a missing bind-mount source (compose does)
        runs = Path(opts.runs_dir)
        (runs if runs.is_absolute() else out.parent / runs).mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(render(compose, header))
    tmp.replace(out)
    return result


# ----------------------------------------------------------------------------- command line
def add_compose_flags(p: argparse.ArgumentParser) -> None:
    add_train_flags(p)
    p.add_argument("--image", default=DEFAULT_IMAGE, help=f"image of every service (default {DEFAULT_IMAGE})")
    p.add_argument("--output", "-o", type=Path,
                   help=f"compose file to write (default docker-compose.yml; with --swarm {DEFAULT_STACK_FILE})")
    p.add_argument("--swarm", action="store_true",
                   help=f"write a Docker Swarm stack file (default {DEFAULT_STACK_FILE}) for `docker stack deploy "
                        "--resolve-image never -c FILE STACK`: overlay networks (internal), deploy.restart_policy "
                        f"(--restart, default {SWARM_DEFAULT_RESTART}), no depends_on: the services wait for the "
                        "prepared run directory (docs/DOCKER.md, \"Swarm\")")
    p.add_argument("--config-dir", type=Path, default=Path("compose"),
                   help="folder for run_config.json, relative to the compose file's folder (default compose)")
    p.add_argument("--runs-dir", type=Path,
                   help="host folder of run directories, relative to the compose file's folder (default runs; "
                        "--out is the same)")
    p.add_argument("--network-mode", choices=NETWORK_MODES, default="auto",
                   help="per-link: one network per edge and per agent-env link; shared: one network + usrpwd "
                        "auth; auto (default): per-link if it fits in --max-networks")
    p.add_argument("--max-networks", type=int,
                   help=f"networks the engine can create (default {DEFAULT_MAX_NETWORKS}: Docker's default pools; "
                        f"with --swarm {SWARM_MAX_NETWORKS}: swarm's default address pool)")
    sec = p.add_argument_group("security (docs/PROTOCOL.md, \"Security\")")
    sec.add_argument("--tls", action="store_true",
                     help="mutual TLS + Zenoh access control per certificate; the prepare service generates a run "
                          "CA and one certificate per service (SAN = the service name); usrpwd stays on")
    sec.add_argument("--insecure", action="store_true",
                     help="no authentication (the same as --no-auth): any container on a run network may read and "
                          "send everything")
    sec.add_argument("--auth", action=argparse.BooleanOptionalAction, default=None,
                     help="Zenoh usrpwd authentication (default: on; passwords generated by the prepare service)")
    p.add_argument("--constraint", action="append", default=[], metavar="GROUP=EXPR",
                   help="with --swarm: a placement constraint (deploy.placement.constraints) for GROUP: all, "
                        "processes (env server and agents), agents, or one service (env-server, agent-<i>, prepare, "
                        "finalize); EXPR as `docker service create --constraint`, e.g. env-server=node.role==worker, "
                        "agents=node.labels.momarl!=env; repeatable (all must hold)")
    add_deadline_flags(p)
    p.add_argument("--restart",
                   help="restart policy of the env-server and agent services: no (default), on-failure[:N], ...; "
                        f"with --swarm no or on-failure[:N] (default {SWARM_DEFAULT_RESTART}), as "
                        "deploy.restart_policy")


def _constraint_arg(text: str) -> tuple[str, str]:
    group, sep, expr = text.partition("=")
    if not sep or not group or not expr:
        raise UserError(f"--constraint takes GROUP=EXPR (e.g. env-server=node.role==worker), got {text!r}")
    return group, expr


def options_from_args(args, argv: list[str] | None = None) -> ComposeOptions:
    if args.cfg__out is not None and args.runs_dir is not None and args.cfg__out != args.runs_dir:
        raise UserError("--out and --runs-dir name the same folder; give one")
    runs_dir = args.runs_dir or args.cfg__out or Path("runs")
    args.cfg__out = None  # the run config holds the containers' path
    cfg = load_run_config(args)
    if args.insecure and (args.tls or args.auth):
        raise UserError("--insecure turns authentication off; it cannot be combined with --tls or --auth")
    if args.insecure:
        print(INSECURE_WARNING.format(cmd="compose"), file=sys.stderr)
    opts = ComposeOptions(run=cfg, image=args.image, output=args.output, config_dir=args.config_dir,
                          runs_dir=runs_dir, network_mode=args.network_mode, max_networks=args.max_networks,
                          auth=False if args.insecure else args.auth, tls=args.tls,
                          deadlines=deadlines_from_args(args), eval_episodes=args.eval_episodes,
                          restart=args.restart, swarm=args.swarm,
                          constraints=[_constraint_arg(c) for c in args.constraint])
    return opts


def main(opts: ComposeOptions, log=print) -> int:
    res = write_compose(opts)
    for w in res.warnings:
        print(f"momarl compose: warning: {w}", file=sys.stderr)
    log(f"wrote {res.compose_file} ({res.services} services, {res.networks} {res.network_mode} network"
        f"{'s' if res.networks != 1 else ''}{' + 1 for prepare and finalize' if res.swarm else ''}) and "
        f"{res.run_config}")
    here = Path(opts.output).parent
    cd = "" if str(here) in ("", ".") else f"cd {shlex.quote(str(here))} && "
    if res.swarm:
        log(f"run it: {cd}docker stack deploy --resolve-image never -c {shlex.quote(Path(opts.output).name)} "
            f"{DEFAULT_STACK_NAME}     (results in {_mount_path(opts.runs_dir)}/{res.run_name}/ once the "
            f"finalize service has completed; docker stack rm {DEFAULT_STACK_NAME} afterwards)")
        return 0
    f = "" if Path(opts.output).name == "docker-compose.yml" else f" -f {shlex.quote(Path(opts.output).name)}"
    log(f"run it: {cd}docker-compose{f} up     (results in {_mount_path(opts.runs_dir)}/{res.run_name}/)")
    return 0
