"""`momarl` command line: a thin layer that parses flags into configs and calls each command's main(config).

The training flags are generated from the config models (launch.flags); each command module owns the flags of
its own options (launch.commands assembles them). A user mistake (agent_node.runtime.config.UserError) prints one line
and exits with status 2 however the CLI is started (`momarl`, `python -m momarl.launch.cli`). `momarl agent` and
`momarl env-server` (the processes of a run, one per container in compose) import only what a process needs:
not the evaluator, scipy, plotting or the other commands (agent_node/runtime/lean.py; benchmarks/bench_memory.py).
"""

from __future__ import annotations

import argparse
import sys

PROCESS_COMMANDS = ("agent", "env-server")


class UsageError(Exception):
    """A flag argparse cannot parse: one line, exit 2 (argparse's own error() prints the usage too)."""


class OneLineErrors(argparse.ArgumentParser):
    def error(self, message: str):
        raise UsageError(f"{message} (see {self.prog} --help)")


def add_process_commands(sub) -> None:
    from momarl.agent_node import process as agent_process
    from momarl.env_server import process as env_process

    p = sub.add_parser("agent", help="one agent process of a `launch` run (reads its run_config.json)")
    agent_process.add_agent_flags(p)
    p.set_defaults(func=lambda args: agent_process.run_agent(args.run_config, args.agent, args.run_dir))
    p = sub.add_parser("env-server", help="the env-server process of a `launch` run")
    env_process.add_env_server_flags(p)
    p.set_defaults(func=lambda args: env_process.run_env_server(args.run_config, args.run_dir))


def build_parser(processes_only: bool = False) -> argparse.ArgumentParser:
    parser = OneLineErrors(prog="momarl", description="Distributed multi-objective multi-agent RL")
    sub = parser.add_subparsers(dest="command", required=True)
    if not processes_only:
        from .commands import add_commands

        add_commands(sub)
    add_process_commands(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    process = bool(argv) and argv[0] in PROCESS_COMMANDS
    if process:
        import momarl.agent_node.runtime.lean  # noqa: F401 - before pydantic imports hashlib (see there)
    from momarl.agent_node.runtime.config import UserError

    try:
        args = build_parser(processes_only=process).parse_args(argv)
        return args.func(args)
    except (UserError, UsageError) as e:
        print(f"momarl: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("momarl: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
