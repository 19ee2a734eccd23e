"""Fill in the secrets a run config asks for: `python -m momarl.agent_node.provision RUN_CONFIG`.

A run config may ask for usrpwd authentication with no passwords yet (`network.auth.passwords` = {}) and for
mutual TLS with no certificates yet (`network.tls.dir` without ca.pem). This fills in both, once: random
passwords, a new run CA and one certificate per process (agent_node/runtime/tls.py). The compose file's `prepare`
service runs it at `docker-compose up`, so that the checked-in run config carries no secret. It prints one
line without any secret in it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .runtime.config import UserError
from .runtime.runconfig import random_passwords, read_run_config, write_run_config
from .runtime.tls import CA_FILE, generate_run_pki


def provision_run_config(path: Path) -> str:
    """Fill in what the run config at `path` asks for and lacks: passwords (auth enabled, passwords {}) and the
    run's certificates (tls enabled, its folder without ca.pem). Rewrites the file (0600) if anything changed.
    -> a one-line account (no secret in it). Raises UserError."""
    cfg, net, spec = read_run_config(path)
    done = []
    if net.auth_on and not net.auth.passwords:
        net = net.model_copy(update={"auth": random_passwords(net.principals())})
        done.append(f"{len(net.principals())} passwords")
    if net.tls_on and not (Path(net.tls.dir) / CA_FILE).exists():
        generate_run_pki(Path(net.tls.dir), net.san_hosts())
        done.append(f"a run CA and {len(net.principals())} certificates in {net.tls.dir}")
    if done:
        write_run_config(path, cfg, net, spec)
    return "generated " + " and ".join(done) if done else "nothing to do (already provisioned)"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m momarl.agent_node.provision",
                                 description="generate the passwords (network.auth) and the run's certificates "
                                             "(network.tls) that a run config asks for and does not have yet")
    ap.add_argument("run_config", type=Path)
    a = ap.parse_args(argv)
    try:
        what = provision_run_config(a.run_config)
    except UserError as e:
        print(f"provision: error: {e}", file=sys.stderr)
        return 2
    print(f"provision: {a.run_config}: {what}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
