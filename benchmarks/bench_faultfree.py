"""Benchmark: a fault-free launched run with the default round schedule equals `momarl train` bit for bit, alone and
with the machine loaded by a second launched run beside it (issue 29).

For each N: `momarl train` (in-process) of the setting, then `momarl launch` with no fault flags and no
--round-schedule (the default) alone, then two such launches at once (the same seed, other run names; 2 (N + 1)
processes on the machine's cores). Per launched run: the values the agents had to do without (metrics.jsonl
values_missing, all iterations), the missing messages by reason (summary.json network.missing_by_reason), whether
theta (and theta at t-hat) equals train's bit for bit, max |theta - theta_train|, and s/iteration (metrics.jsonl
wall_time, median of iterations 2..T).

    python -m benchmarks.bench_faultfree                  # N = 10 (T = 5) and N = 30 (T = 3), default params
    python -m benchmarks.bench_faultfree --quick          # smoke test: N = 4, small params
    python -m benchmarks.bench_faultfree --n 10 --T 8

The results go to benchmarks/results/bench_faultfree.{json,md} (docs/BENCHMARKS.md is not touched).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks._common import ROOT, command_line, machine_info, machine_line, md_table, write_results
from benchmarks.processes import LaunchedRun

NAME = "bench_faultfree"
QUICK_PARAMS = ["--k-lambda", "2", "--consensus-rounds", "4"]


def _train(out: Path, n: int, T: int, seed: int, quick: bool) -> Path:
    from momarl.agent_node.runtime.config import load_config
    from momarl.launch.run import train

    params = {"iterations": T, **({"k_lambda": 2, "consensus_rounds": 4} if quick else {})}
    cfg = load_config(None, {"seed": seed, "out": out, "run_name": f"train-n{n}", "progress": False,
                             "env": {"n_agents": n}, "params": params})
    train(cfg, eval_episodes=10, log=lambda *a: None)
    return out / f"train-n{n}"


def _launch_args(out: Path, name: str, n: int, T: int, seed: int, quick: bool) -> list[str]:
    return ["--agents", str(n), "--iterations", str(T), "--seed", str(seed), "--out", str(out), "--run-name", name,
            "--no-progress", "--eval-episodes", "10", "--startup-timeout", "300", *(QUICK_PARAMS if quick else [])]


def _measure(run_dir: Path, ref: Path) -> dict:
    metrics = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    summary = json.loads((run_dir / "summary.json").read_text())
    pa, pb = np.load(ref / "policy.npz"), np.load(run_dir / "policy.npz")
    keys = [k for k in ("theta", "theta_t_hat") if k in pa.files]
    walls = [m["wall_time"] for m in metrics]
    return {"values_missing": int(sum(m["values_missing"] for m in metrics)),
            "missing_by_reason": summary["network"].get("missing_by_reason"),
            "bit_identical": all(k in pb.files and np.array_equal(pa[k], pb[k]) for k in keys),
            "theta_max_abs_diff": float(np.abs(pa["theta"] - pb["theta"]).max()),
            "s_per_it": float(np.median(walls[1:] if len(walls) > 1 else walls)), "walls": walls}


def _launched(out: Path, names: list[str], n: int, T: int, seed: int, quick: bool) -> list[Path]:
    """The launches of `names` at once (the launcher's default round schedule, no faults)."""
    runs = [LaunchedRun(_launch_args(out, name, n, T, seed, quick), out / name, launcher_default=True)
            for name in names]
    started = []
    try:
        for r in runs:
            started.append(r.__enter__())
        for r in runs:
            rc = r.wait(timeout=7200)
            if rc != 0:
                raise RuntimeError(f"launch {r.run_dir.name} failed:\n{r.output()[-3000:]}")
    finally:
        for r in started:
            r.__exit__(None, None, None)
    return [out / name for name in names]


def render(data: dict) -> str:
    rows = []
    for r in data["rows"]:
        by = r["missing_by_reason"] or {}
        rows.append([str(r["n"]), str(r["T"]), r["load"], r["name"], str(r["values_missing"]),
                     f"{by.get('drop', '?')} / {by.get('late', '?')} / {by.get('gone', '?')}",
                     "yes" if r["bit_identical"] else "no", f"{r['theta_max_abs_diff']:.1e}", f"{r['s_per_it']:.2f}"])
    head = ["N", "T", "machine", "run", "values missing (all iterations)", "messages missing: drop / late / gone",
            "theta == train bit for bit", "max |theta - theta_train|", "s / iteration (median of 2..T)"]
    return "\n".join([f"Command: `{data['command']}` (total {data['total_min']:.1f} min)", "",
                      machine_line(data["machine"]), "",
                      f"Setting: {data['setting']}; no fault flags, the default round schedule; seed {data['seed']}. "
                      "alone = one launched run; loaded = two launched runs of the same setting at once.", "",
                      md_table(head, rows)])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--n", type=int, action="append", help="N (repeatable; default 10 and 30)")
    ap.add_argument("--T", type=int, help="iterations per run (default: 5 at N <= 10, else 3)")
    ap.add_argument("--seed", type=int, default=3)
    args = ap.parse_args()
    start = time.perf_counter()
    ns = args.n or ([4] if args.quick else [10, 30])
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_faultfree-") as d:
        out = Path(d)
        for n in ns:
            T = args.T or (2 if args.quick else 5 if n <= 10 else 3)
            ref = _train(out, n, T, args.seed, args.quick)
            for load, names in (("alone", [f"n{n}-alone"]), ("loaded", [f"n{n}-a", f"n{n}-b"])):
                for run_dir in _launched(out, names, n, T, args.seed, args.quick):
                    r = {"n": n, "T": T, "load": load, "name": run_dir.name, **_measure(run_dir, ref)}
                    print(f"N = {n} {load:6s} {run_dir.name}: values missing {r['values_missing']}, bit-identical "
                          f"{r['bit_identical']}, {r['s_per_it']:.2f} s/it", flush=True)
                    rows.append(r)
    data = {"quick": args.quick, "command": command_line(), "machine": machine_info(), "seed": args.seed,
            "setting": "N = 4 ring, K_lambda = 2, L = 4" if args.quick else "ring, the default params",
            "rows": rows, "total_min": (time.perf_counter() - start) / 60}
    md = render(data)
    print(md)
    jpath, mpath = write_results(NAME, args.quick, data, md)
    print(f"\nwrote {jpath.relative_to(ROOT)} and {mpath.relative_to(ROOT)}")
    return 0 if all(r["bit_identical"] and r["values_missing"] == 0 for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
