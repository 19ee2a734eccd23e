"""An intruder for runs with `--tls`: `python tests/tls_intruder.py --run-config F --connect EP [options]`.

Its own OS process and Zenoh session (a test process never opens one). It connects to one endpoint, with
or without a certificate (`--cert-dir D --as PRINCIPAL`: D/ca.pem as its root, D/PRINCIPAL.pem and .key as
its certificate) and usrpwd credentials, subscribes to everything of the run and to the exact keys a
neighbour would (`--subscribe`), publishes garbage on `--publish` keys, and prints one JSON line: whether a
link came up, the keys it received samples on and the liveliness tokens it saw.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from zenoh_tools import probe  # run as a script: tests/ is on sys.path

from momarl.agent_node.runtime.runconfig import read_run_config
from momarl.agent_node.runtime.sessions import _base, tls_link_section

TOOL = Path(__file__).resolve()


def tls_intruder(run_config: Path, connect: str, cert_dir: Path | None, principal: str | None, user: str | None,
                 password: str | None, subscribe: list[str], publish: list[str], duration: float,
                 link_wait: float) -> dict:
    _cfg, net, _spec = read_run_config(run_config)
    conf = _base([], [connect])
    transport: dict = conf["transport"]  # _base's settings (no shared memory) stay; the security sections join
    if cert_dir is not None:
        transport["link"] = tls_link_section(cert_dir, principal)
        del transport["link"]["protocols"]  # an intruder may try anything
    if user is not None:
        transport["auth"] = {"usrpwd": {"user": user, "password": password}}
    return probe(conf, net.run_id, subscribe, publish, duration, link_wait)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--run-config", type=Path, required=True)
    ap.add_argument("--connect", required=True)
    ap.add_argument("--cert-dir", type=Path)
    ap.add_argument("--as", dest="principal")
    ap.add_argument("--user")
    ap.add_argument("--password")
    ap.add_argument("--subscribe", action="append", default=[])
    ap.add_argument("--publish", action="append", default=[])
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--link-wait", type=float, default=3.0)
    a = ap.parse_args(argv)
    print(json.dumps(tls_intruder(a.run_config, a.connect, a.cert_dir, a.principal, a.user, a.password,
                                  a.subscribe, a.publish, a.duration, a.link_wait)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
