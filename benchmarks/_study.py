"""Benchmarks whose grid is a study (`momarl study`, launch.study): the runner, its folder, and what a benchmark
reads from it.

A benchmark of this kind names its grid in a study file under benchmarks/studies/ (run as it is by
`momarl study FILE --out DIR`, or by the benchmark with its flags applied: fewer seeds, fewer iterations), runs it
into a study folder (default benchmarks/results/studies/<study>/, resumable: the same command again runs only the
cells not done) and renders its tables only from that folder: study.json (every cell with its final J^m and run
directory) and the cells' own run-directory files (metrics.jsonl, the checkpoints, the agents' reports). So
anyone can recompute a table from the trials (`--from DIR`). Such a benchmark writes benchmarks/results/<name>.json
and .md and prints its block; it does not rewrite docs/BENCHMARKS.md.
"""

from __future__ import annotations

import json
import sys
import tempfile
import tomllib
from pathlib import Path
from typing import NoReturn

import numpy as np

from benchmarks._common import ROOT, write_results

STUDIES = ROOT / "benchmarks" / "studies"
STUDY_OUT = ROOT / "benchmarks" / "results" / "studies"


def fail(prog: str, msg: str) -> NoReturn:
    """A user mistake: one line, exit 2."""
    print(f"{prog}: error: {msg}", file=sys.stderr)
    raise SystemExit(2)


# ----------------------------------------------------------------------------------------------- study files
def read_study(name: str) -> dict:
    """benchmarks/studies/<name>.toml, parsed."""
    return tomllib.loads((STUDIES / f"{name}.toml").read_text())


def with_overrides(study: dict, seeds: list[int] | None = None, iterations: int | None = None,
                   eval_episodes: int | None = None, keep=None) -> dict:
    """The study with its seeds, base iterations or evaluation episodes replaced and (keep: a predicate on a
    condition table) only some of its conditions."""
    out = json.loads(json.dumps(study))
    if seeds is not None:
        out["seeds"] = list(seeds)
    if iterations is not None:
        out.setdefault("base", {}).setdefault("params", {})["iterations"] = int(iterations)
    if eval_episodes is not None:
        out["eval_episodes"] = int(eval_episodes)
    if keep is not None:
        out["condition"] = [c for c in out["condition"] if keep(c)]
    return out


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a TOML basic string for the text a study holds
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"no TOML for {type(v).__name__}")


def toml_text(study: dict) -> str:
    """A study dict as TOML (top-level values, [base.*] tables, [[condition]] with inline tables)."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in study.items() if k not in ("base", "condition")]
    base = study.get("base", {})
    plain = {k: v for k, v in base.items() if not isinstance(v, dict)}
    if plain:
        lines += ["", "[base]"] + [f"{k} = {_toml_value(v)}" for k, v in plain.items()]
    for k, v in base.items():
        if isinstance(v, dict):
            lines += ["", f"[base.{k}]"] + [f"{f} = {_toml_value(x)}" for f, x in v.items()]
    for c in study.get("condition", []):
        lines += ["", "[[condition]]"] + [f"{f} = {_toml_value(x)}" for f, x in c.items()]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------------- running
def run_study(prog: str, study: dict, out: Path, workers: int | None) -> dict:
    """`momarl study` of the study into out (cells done already are skipped); returns its study.json."""
    from momarl.launch.cli import main as momarl

    with tempfile.TemporaryDirectory(prefix="bench-study-") as tmp:
        path = Path(tmp) / f"{study['name']}.toml"
        path.write_text(toml_text(study))
        argv = ["study", str(path), "--out", str(out), "--no-progress"]
        if workers is not None:
            argv += ["--workers", str(workers)]
        # the same cells by hand: the runner copies the study file into the folder
        print(f"momarl study {out / 'study.toml'} --out {out}" + (f" --workers {workers}" if workers is not None
                                                                   else ""), flush=True)
        rc = momarl(argv)
    if rc == 2:
        raise SystemExit(2)  # momarl printed the one line
    if rc != 0:
        fail(prog, f"study {study['name']} in {out} did not finish (exit {rc}); see {out / 'state.json'}; the same "
                   "command runs the cells not done")
    return load_report(prog, out)


def load_report(prog: str, out: Path) -> dict:
    """The study.json of a finished study folder (every cell done)."""
    path = Path(out) / "study.json"
    try:
        report = json.loads(path.read_text())
    except FileNotFoundError:
        fail(prog, f"{out} holds no study report ({path.name}); run the benchmark (or momarl study) into it first")
    except ValueError:
        fail(prog, f"{path} is unreadable")
    missing = [f"{r['condition']}-s{r['seed']}" for r in report["cell_rows"] if r["status"] != "done"]
    if missing:
        fail(prog, f"{out}: {len(missing)} cell(s) not done ({', '.join(missing[:4])}"
                   f"{', ...' if len(missing) > 4 else ''}); run the study again to finish them")
    return report


def cells(report: dict) -> dict[str, list[dict]]:
    """condition -> its cells' rows of study.json (seed order)."""
    out: dict[str, list[dict]] = {}
    for r in sorted(report["cell_rows"], key=lambda r: r["seed"]):
        out.setdefault(r["condition"], []).append(r)
    return out


# ----------------------------------------------------------------------------------------------- a cell's files
def run_dir(row: dict, root: Path | None = None) -> Path:
    """The cell's run directory (study.json holds it as the study wrote it; a moved study folder: its runs/)."""
    p = Path(row["run_dir"])
    if not p.exists() and root is not None:
        p = Path(root) / "runs" / p.name
    return p


def metrics(rd: Path) -> list[dict]:
    from momarl.agent_node.runtime.rundir import RunDir, read_jsonl

    return read_jsonl(RunDir(rd).metrics)


def final_lambda_disagreement(rd: Path) -> float:
    """max_i ||lambda_{i,T} - mean_j lambda_{j,T}||_1 of update (17) at the end: the in-process engine's last
    checkpoint (every agent's lambda), or a launched run's last agent reports."""
    from momarl.agent_node.runtime.rundir import RunDir

    files = RunDir(rd)
    if files.train_checkpoint.exists():
        from momarl.launch.run import load_train_checkpoint

        ck = load_train_checkpoint(files.train_checkpoint)
        lam = np.array([a["lam"] for a in ck["engine"]["agents"]], dtype=np.float64)
    else:
        lam = np.array(last_agent_reports(rd, "lam"), dtype=np.float64)
    return float(np.abs(lam - lam.mean(axis=0)).sum(axis=1).max())


def last_agent_reports(rd: Path, key: str) -> list:
    """A launched run: `key` of each agent's report of the last iteration (agents/agent_<i>.jsonl)."""
    cfg = json.loads((Path(rd) / "config.json").read_text())
    n, T = cfg["env"]["n_agents"], cfg["params"]["iterations"]
    out = []
    for i in range(n):
        lines = [json.loads(x) for x in (Path(rd) / "agents" / f"agent_{i}.jsonl").read_text().splitlines() if x]
        last = [r for r in lines if r.get("t") == T and not r.get("skipped")]
        out.append(last[-1][key])
    return out


def theta(rd: Path) -> np.ndarray:
    from momarl.agent_node.runtime.rundir import RunDir

    with np.load(RunDir(rd).policy, allow_pickle=False) as z:
        return np.asarray(z["theta"], dtype=np.float64)


# ----------------------------------------------------------------------------------------------- output
def publish_study(name: str, quick: bool, data: dict, markdown: str) -> None:
    """Print the block and write benchmarks/results/[quick/]<name>.json and .md (never docs/BENCHMARKS.md)."""
    print(markdown)
    jpath, mpath = write_results(name, quick, data, markdown)
    print(f"\nwrote {jpath.relative_to(ROOT)} and {mpath.relative_to(ROOT)}"
          + ("" if quick else f"; docs/BENCHMARKS.md's <!-- {name}:begin/end --> block is left as it is: the block "
                              "above is its new text"))
