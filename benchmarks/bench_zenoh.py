"""Benchmarks of the multi-process Zenoh runtime (`momarl launch`) on this machine; prints a markdown section.

    /work/venv/bin/python -m benchmarks.bench_zenoh [--iterations 3] [--sizes 4 10 20] [--output FILE]

Measures
  1. messages and bytes per agent per iteration for N = 4, 10, 20 processes (ring, default parameters),
  2. wall time per iteration, `launch` vs in-process `train`, N = 10,
  3. the env-step round trip an agent sees (action out -> own state/reward in) vs a raw Zenoh ping-pong
     between two processes with the same session settings, measured in the same benchmark run,
  4. process start-up to the first env step for N = 10,
  5. the cost of the security settings: --insecure, usrpwd (the default) and --tls (mutual TLS + access
     control) side by side, small N, interleaved repeats (`--security-only` runs just this part).
  6. `--per-message [--before REF]` (issue 10, item 3): the fault-free per-message cost, side by side in one run:
     launched N = 10 s/iteration with both round schedules (and, with --before, the same from a git worktree of REF,
     the code before a change, each case run by both back to back in alternating order), the bare-transport floor
     (benchmarks/zenoh_floor.py floor: a ring round of 10 processes and an env step of 11) measured between them,
     in-process `momarl train`, the env step as an agent sees it, CPU per agent process, and what the 1.5x-floor
     and 3x-train targets leave per round for the runtime's own work (from those medians); writes
     benchmarks/results/bench_zenoh_permsg.{json,md} and its block of docs/BENCHMARKS.md.
Everything runs on loopback; results depend on the load of the machine (other processes share the cores).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.processes import run_tool
from benchmarks.zenoh_floor import TOOL, run_floor
from momarl.agent_node.runtime.config import load_config
from momarl.agent_node.runtime.runconfig import free_ports
from momarl.launch.launch import LaunchOptions, launch
from momarl.launch.run import train


def _lines(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


def run_launch(out: Path, name: str, n: int, iterations: int, extra: dict | None = None, **opts) -> Path:
    cfg = load_config(None, {"env": {"n_agents": n}, "params": {"iterations": iterations, **(extra or {})},
                             "out": out, "run_name": name, "progress": False})
    launch(LaunchOptions(run=cfg, eval_episodes=10, **opts), log=lambda *a: None)
    return out / name


SECURITY_MODES = {"--insecure": {"auth": False}, "usrpwd (default)": {}, "--tls": {"tls": True}}


def _lockstep() -> dict:
    """Rounds that wait for every neighbour (theta == train in every run), where the runtime has that choice."""
    from momarl.agent_node.runtime.netmodels import Deadlines

    return {"deadlines": Deadlines(round_schedule="lockstep")} if "round_schedule" in Deadlines.model_fields else {}


def security_section(tmp: Path, n: int, iterations: int, repeats: int) -> list[str]:
    """Per-iteration wall time, env-step round trip and start-up for each security setting; the modes take
    turns within each repeat so that a change of the machine's load hits all of them alike."""
    res: dict[str, dict[str, list[float]]] = {m: {"it": [], "runs": [], "rtt": [], "start": [], "bytes": []}
                                              for m in SECURITY_MODES}
    thetas = {}
    for k in range(repeats):
        for mode, opts in SECURITY_MODES.items():
            d = run_launch(tmp, f"sec-{n}-{k}-{len(res[mode]['it'])}-{mode.strip('-').split()[0]}", n, iterations,
                           **opts, **_lockstep())
            m = _lines(d / "metrics.jsonl")
            res[mode]["it"] += [r["wall_time"] for r in m[1:] or m]
            res[mode]["runs"].append(statistics.median(r["wall_time"] for r in m[1:] or m))
            reps = [r for i in range(n) for r in _lines(d / "agents" / f"agent_{i}.jsonl") if r["t"] > 1]
            res[mode]["rtt"] += [r["env_rtt_s"]["p50"] for r in reps]
            res[mode]["start"].append(json.loads((d / "summary.json").read_text())["startup_s"])
            res[mode]["bytes"].append(m[-1]["bytes_per_agent"])
            thetas[d.name] = np.load(d / "policy.npz")["theta"]
            res[mode].setdefault("misses", []).append(
                json.loads((d / "summary.json").read_text())["network"]["round_deadline_misses"])
    first = next(iter(thetas.values()))
    same = all(np.array_equal(t, first) for t in thetas.values())
    base = statistics.median(res["--insecure"]["it"])
    out = [f"### Security settings, N = {n} (issue 12)\n",
           f"`momarl launch` with each setting, {iterations} iterations per run, {repeats} runs per setting taken "
           "in turns; medians over iterations 2..T of all runs. Same theta in every run: "
           f"{'yes' if same else 'NO'}.\n",
           "| setting | wall / iteration | vs --insecure | per-run medians | env step p50 (agent) | spawn to ready "
           "| app bytes / agent | round deadline misses |",
           "|---|---|---|---|---|---|---|---|"]
    for mode, r in res.items():
        it = statistics.median(r["it"])
        runs = " ".join(f"{x:.2f}" for x in r["runs"])
        out.append(f"| {mode} | {it:.3f} s | {100 * (it / base - 1):+.1f} % | {runs} | "
                   f"{ms(statistics.median(r['rtt']))} | "
                   f"{statistics.median(r['start']):.2f} s | {statistics.median(r['bytes']):,.0f} | "
                   f"{sum(r['misses'])} |")
    out.append("\nThe byte counts are the application's payloads (the same in every mode); TLS adds its record "
               "overhead and the handshake on the wire, which these counters do not see.\n")
    return out


def run_train(out: Path, name: str, n: int, iterations: int, extra: dict | None = None) -> Path:
    cfg = load_config(None, {"env": {"n_agents": n}, "params": {"iterations": iterations, **(extra or {})},
                             "out": out, "run_name": name, "progress": False})
    train(cfg, eval_episodes=10, log=lambda *a: None)
    return out / name


def pingpong(count: int = 2000, size: int = 128) -> dict:
    a, b = free_ports(2)
    la, lb = f"tcp/127.0.0.1:{a}", f"tcp/127.0.0.1:{b}"
    pong = subprocess.Popen([sys.executable, str(TOOL), "pingpong", "--role", "pong", "--listen", lb,
                             "--connect", la], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        return run_tool(TOOL, ["pingpong", "--role", "ping", "--listen", la, "--connect", lb, "--count", str(count),
                         "--size", str(size)], timeout=120)
    finally:
        try:
            pong.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(pong.pid, 9)
            pong.wait()


def ms(x: float) -> str:
    return f"{x * 1e3:.2f} ms"


# ----------------------------------------------------------------------------- 6. the per-message cost
PERMSG = "bench_zenoh_permsg"
STEPS_PER_ITERATION = 21  # H + 1 env steps of the default setting


def _cli_run(tree: Path, out: Path, name: str, command: str, iterations: int, *extra: str) -> Path:
    """`python -m momarl.launch.cli COMMAND` with cwd = tree, so that tree's packages are the ones imported (they come
    before the editable install on sys.path)."""
    args = [sys.executable, "-m", "momarl.launch.cli", command, "--iterations", str(iterations), "--out", str(out),
            "--run-name", name, "--no-progress", "--eval-episodes", "10", *extra]
    r = subprocess.run(args, cwd=tree, capture_output=True, text=True, timeout=1800, stdin=subprocess.DEVNULL)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(args[2:])} in {tree} failed ({r.returncode}):\n"
                           f"{r.stdout[-2000:]}{r.stderr[-2000:]}")
    return out / name


def _launched_row(d: Path, n: int) -> dict:
    m = _lines(d / "metrics.jsonl")
    reps = [r for i in range(n) for r in _lines(d / "agents" / f"agent_{i}.jsonl") if r["t"] > 1]
    env = [r for r in _lines(d / "env_metrics.jsonl") if r["t"] > 1 and "cpu_s" in r]  # (not in older code)
    return {"s_per_it": statistics.median(r["wall_time"] for r in m[1:] or m),
            "env_cpu_per_step": statistics.median(r["cpu_s"] for r in env) / STEPS_PER_ITERATION if env else None,
            "cpu_per_agent_it": statistics.median(r["cpu_s"] for r in reps),
            "main_cpu_per_agent_it": statistics.median(r["main_thread_cpu_s"] for r in reps),
            "env_step_p50": statistics.median(r["env_rtt_s"]["p50"] for r in reps),
            "rounds": m[-1]["messages_per_agent"] / 2}


def per_message(tmp: Path, iterations: int, repeats: int, before: str | None, drop: float = 0.0) -> dict:
    """Launched vs floor vs train, N = 10 default setting, fault-free; with `before`, also the code of that commit
    (a temporary git worktree), each case run by the two trees back to back, in alternating order; with `drop`, also
    an adaptive run with that drop rate on every agent-agent link (bench_rounds' row, side by side)."""
    from benchmarks._common import ROOT, worktree_of

    trees = {"after": ROOT}
    runs: list[dict] = []
    floors: list[dict] = []
    trains: list[dict] = []
    with contextlib.ExitStack() as stack:
        if before:
            trees = {"before": stack.enter_context(worktree_of(before, tmp / "before")), "after": ROOT}
        cases = [("adaptive", 0.0), ("lockstep", 0.0)] + ([("adaptive", drop)] if drop else [])
        for k in range(repeats):
            # each case by the two trees back to back, first one then the other in turn (the machine's speed drifts
            # within a repeat: a fixed order would give one tree the later, slower, place every time)
            order = list(trees.items())[::1 if k % 2 == 0 else -1]
            for sched, p in cases:
                for label, tree in order:
                    d = _cli_run(tree, tmp / "runs", f"{label}-{sched}-{p}-{k}", "launch", iterations,
                                 "--round-schedule", sched, *(["--drop", str(p)] if p else []))
                    runs.append({"code": label, "schedule": sched, "drop": p, "repeat": k,
                                 "load": os.getloadavg()[0], **_launched_row(d, 10)})
                    print(f"{label:6s} {sched:9s} drop {p:.0%} {runs[-1]['s_per_it']:.3f} s/it "
                          f"(load {runs[-1]['load']:.1f})", flush=True)
            for label, tree in order:
                d = _cli_run(tree, tmp / "runs", f"{label}-train-{k}", "train", iterations)
                m = _lines(d / "metrics.jsonl")
                trains.append({"code": label, "repeat": k,
                               "s_per_it": statistics.median(r["wall_time"] for r in m[1:])})
            ring_r, env_r = run_floor("ring", 10, 1000), run_floor("env", 11, 1000)
            ring, env = ring_r["per_round_s"], env_r["per_round_s"]
            floors.append({"repeat": k, "ring_round_s": ring, "env_step_s": env,
                           "ring_cpu_per_round_s": ring_r["cpu_per_round_s"],
                           "ring_main_cpu_per_round_s": ring_r["main_cpu_per_round_s"],
                           "env_server_cpu_per_step_s": env_r["cpu_per_round_s"]})
            print(f"floor: ring round {ms(ring)}, env step {ms(env)}", flush=True)
    return {"iterations": iterations, "repeats": repeats, "before": before, "drop": drop, "runs": runs,
            "floors": floors, "trains": trains}


def render_per_message(data: dict) -> str:
    from benchmarks._common import machine_line, md_table

    med = statistics.median
    fl = data["floors"]
    ring, env = med(f["ring_round_s"] for f in fl), med(f["env_step_s"] for f in fl)
    rounds = data["runs"][0]["rounds"]
    it_floor = rounds * ring + STEPS_PER_ITERATION * env
    it_floor_of = {f["repeat"]: rounds * f["ring_round_s"] + STEPS_PER_ITERATION * f["env_step_s"] for f in fl}
    env_of = {f["repeat"]: f["env_step_s"] for f in fl}
    codes = [c for c in ("before", "after") if any(r["code"] == c for r in data["runs"])]
    train = {c: med(t["s_per_it"] for t in data["trains"] if t["code"] == c) for c in codes}
    out = [f"Command: `{data['command']}` (total {data['total_min']:.1f} min)", "", machine_line(data["machine"]), "",
           f"N = 10 ring, default setting ({rounds:.0f} neighbour rounds + {STEPS_PER_ITERATION} env steps per "
           f"iteration), fault-free, {data['iterations']} iterations per run, s/iteration = median of iterations "
           f"2..T (metrics.jsonl wall_time); {data['repeats']} repeats"
           + (f", the code before (commit {data['before']}) and after run back to back for each case, in alternating "
              "order" if data["before"] else "")
           + ", the floor measured in every repeat; medians over the repeats (per-run values in brackets); the x floor "
           "columns are the medians of each run against the floor of its own repeat (the load changes between "
           "repeats). CPU columns: process CPU time, every thread (Zenoh's too), and its main thread's; an agent's "
           "for its whole iteration (rounds, env steps, learning), the floor's for the same "
           f"{rounds:.0f} rounds in a ring process (benchmarks/zenoh_floor.py floor) and per step in the env floor's "
           "server.", ""]
    rows = []
    cases = [("adaptive", 0.0), ("lockstep", 0.0)] + ([("adaptive", data["drop"])] if data.get("drop") else [])
    for sched, p in cases:
        for c in codes:
            rs = [r for r in data["runs"] if r["code"] == c and r["schedule"] == sched and r.get("drop", 0.0) == p]
            s = med(r["s_per_it"] for r in rs)
            step = med(r["env_step_p50"] for r in rs)
            what = f"launched, {sched}" + (f", {p:.0%} drop" if p else "") + (f" ({c})" if len(codes) > 1 else "")
            x_floor = med(r["s_per_it"] / it_floor_of[r["repeat"]] for r in rs)  # against the same repeat's floor
            x_step = med(r["env_step_p50"] / env_of[r["repeat"]] for r in rs)
            env_cpu = [r["env_cpu_per_step"] for r in rs if r.get("env_cpu_per_step") is not None]
            rows.append([what,
                         f"{s:.3f} [" + " ".join(f"{r['s_per_it']:.2f}" for r in rs) + "]",
                         f"{x_floor:.2f}x", f"{s / train[c]:.1f}x", f"{step * 1e3:.2f}", f"{x_step:.1f}x",
                         f"{med(env_cpu) * 1e3:.2f}" if env_cpu else "",
                         f"{med(r['cpu_per_agent_it'] for r in rs):.3f}",
                         f"{med(r['main_cpu_per_agent_it'] for r in rs):.3f}"])
    for c in codes:
        rows.append(["in-process `momarl train`" + (f" ({c})" if len(codes) > 1 else ""),
                     f"{train[c]:.3f} [" + " ".join(f"{t['s_per_it']:.2f}" for t in data["trains"] if t["code"] == c)
                     + "]", f"{train[c] / it_floor:.2f}x", "1.0x", "", "", "", "", ""])
    # A floor process's CPU (older results have none): the server's per env step, and a ring process's for the
    # rounds of an iteration, next to what an agent spends on its whole iteration.
    has_cpu = all("ring_cpu_per_round_s" in f for f in fl)
    rows.append([f"floor: {rounds:.0f} bare ring rounds ({ring * 1e3:.2f} ms) + {STEPS_PER_ITERATION} bare env steps "
                 f"({env * 1e3:.2f} ms)", f"{it_floor:.3f} [" + " ".join(f"{it_floor_of[f['repeat']]:.2f}" for f in fl)
                 + "]", "1.00x", "", f"{env * 1e3:.2f} [" + " ".join(f"{f['env_step_s'] * 1e3:.2f}" for f in fl) + "]",
                 "1.0x",
                 f"{med(f['env_server_cpu_per_step_s'] for f in fl) * 1e3:.2f}" if has_cpu else "",
                 f"{rounds * med(f['ring_cpu_per_round_s'] for f in fl):.3f}" if has_cpu else "",
                 f"{rounds * med(f['ring_main_cpu_per_round_s'] for f in fl):.3f}" if has_cpu else ""])
    out.append(md_table(["what", "s / iteration", "x floor", "x train", "env step p50 [ms]", "x bare env step",
                         "env server CPU / step [ms]", "CPU / agent / iteration [s]", "of it main thread [s]"], rows))
    budget = _budget(data, rounds, it_floor, train[codes[-1]], codes[-1], len(codes) > 1) if has_cpu else ""
    if budget:
        out += ["", budget]
    return "\n".join(out)


def _budget(data: dict, rounds: float, it_floor: float, train_s: float, code: str, both: bool) -> str:
    """What each fault-free target leaves for the runtime's own per-message work, from the run's medians: the
    processes are CPU-bound (s/iteration ~ their CPU over the cores, times the measured factor k), so a target time
    allows the agents so much CPU; from it go a floor process's CPU for the same rounds (the transport, almost no
    Python) and the algorithm's own compute (in-process train per agent, an upper bound: it also steps the
    environment and moves the messages). The rest, per round, is what receiving, checking, encoding and sending a
    round's messages and its bookkeeping may cost, against what they cost now."""
    from benchmarks._common import md_table

    med = statistics.median
    n, cores = 10, data["machine"]["nproc"]
    fl = data["floors"]
    floor_agent = rounds * med(f["ring_cpu_per_round_s"] for f in fl)
    algorithm = train_s / n
    rows = []
    for sched in ("adaptive", "lockstep"):
        rs = [r for r in data["runs"] if r["code"] == code and r["schedule"] == sched and not r.get("drop")]
        env_cpu = [r["env_cpu_per_step"] for r in rs if r.get("env_cpu_per_step") is not None]
        if not rs or not env_cpu:
            continue
        agent, env_it = med(r["cpu_per_agent_it"] for r in rs), STEPS_PER_ITERATION * med(env_cpu)
        k = med(r["s_per_it"] for r in rs) / ((n * agent + env_it) / cores)
        spent = (agent - floor_agent - algorithm) / rounds
        for target, wall in (("1.5x the floor", 1.5 * it_floor), ("3x train", 3 * train_s)):
            allowed = (wall * cores / k - env_it) / n
            left = (allowed - floor_agent - algorithm) / rounds
            rows.append([f"{sched}: {target}", f"{wall:.3f}", f"{k:.2f}", f"{allowed:.3f}",
                         f"{floor_agent:.3f} + {algorithm:.3f}", f"{left * 1e6:.0f}", f"{spent * 1e6:.0f}",
                         f"{spent / left:.1f}x" if left > 0 else "no room"])
    if not rows:  # runs of code without the env server's CPU in its metrics
        return ""
    return ("What each target leaves for the runtime's own work, from the medians above"
            + (f" (the code {code})" if both else "") + ": "
            "s/iteration = k x (10 agents' CPU + the env server's) / " + str(cores) + " cores, k measured; the CPU an "
            "agent may spend at the target's s/iteration, less a floor process's CPU for the same rounds and the "
            "algorithm's own compute (in-process `train` per agent, an upper bound), per round: what receiving, "
            "checking, encoding and sending a round's messages and its bookkeeping may cost, against what they cost "
            "now (an agent's CPU less the same two).\n\n"
            + md_table(["schedule: target", "s / iteration at the target", "k", "CPU / agent allowed [s]",
                        "floor + algorithm [s]", "left / round [us]", "spent / round now [us]", "cut needed"], rows))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iterations", type=int, default=3, help="iterations per launch run (default 3)")
    ap.add_argument("--sizes", type=int, nargs="+", default=[4, 10, 20], help="N for messages/bytes (4 10 20)")
    ap.add_argument("--repeats", type=int, default=2, help="N = 10 launch/train timing repeats (default 2)")
    ap.add_argument("--output", type=Path, help="also write the markdown section to this file")
    ap.add_argument("--security-n", type=int, default=4, help="N for the security settings part (default 4)")
    ap.add_argument("--security-repeats", type=int, default=3, help="runs per security setting (default 3)")
    ap.add_argument("--security-only", action="store_true", help="run only the security settings part")
    ap.add_argument("--per-message", action="store_true", help="run only part 6, the fault-free per-message cost")
    ap.add_argument("--before", metavar="REF", help="part 6: also the code of this commit, side by side")
    ap.add_argument("--drop", type=float, default=0.0, help="part 6: also an adaptive run at this drop rate")
    args = ap.parse_args(argv)
    T = args.iterations
    tmp = Path(tempfile.mkdtemp(prefix="bench_zenoh_"))
    lines: list[str] = []
    if args.per_message:
        from benchmarks._common import command_line, machine_info, publish

        start = time.perf_counter()
        data = {"command": command_line(), "machine": machine_info(),
                **per_message(tmp, T, args.repeats, args.before, args.drop)}
        data["total_min"] = (time.perf_counter() - start) / 60
        publish(PERMSG, False, data, render_per_message(data))
        return 0
    if args.security_only:
        lines.append(f"Measured {time.strftime('%Y-%m-%d %H:%M')} on {platform.machine()} with {os.cpu_count()} "
                     f"cores, Python {platform.python_version()}, loopback, default parameters.\n")
        lines.append(f"Command: `python -m benchmarks.bench_zenoh --security-only --iterations {T} --security-n "
                     f"{args.security_n} --security-repeats {args.security_repeats}`\n")
        lines += security_section(tmp, args.security_n, T, args.security_repeats)
        text = "\n".join(lines)
        print(text)
        if args.output:
            args.output.write_text(text + "\n")
        return 0

    # 3a. the floor, first (idle machine state is the same as for the runs below)
    pp = pingpong()

    # 1. messages and bytes per agent per iteration
    size_rows = []
    for n in args.sizes:
        d = run_launch(tmp, f"size{n}", n, T)
        m, nm = _lines(d / "metrics.jsonl"), _lines(d / "net_metrics.jsonl")
        size_rows.append((n, m[-1]["messages_per_agent"], m[-1]["bytes_per_agent"],
                          nm[-1]["env_messages_per_agent"], nm[-1]["env_bytes_per_agent"],
                          nm[-1]["env_server_messages_sent"], statistics.median(r["wall_time"] for r in m)))

    # 2. wall time per iteration, N = 10, launch vs train (median over iterations 2..T, best of repeats)
    launch_it, train_it, rtts, startups, first_steps, cpu = [], [], [], [], [], []
    for k in range(args.repeats):
        d = run_launch(tmp, f"launch10-{k}", 10, T)
        m = _lines(d / "metrics.jsonl")
        launch_it.append(statistics.median(r["wall_time"] for r in m[1:] or m))
        s = json.loads((d / "summary.json").read_text())
        startups.append(s["startup_s"])
        first_steps.append(s["startup_to_first_step_s"])
        reps = [r for i in range(10) for r in _lines(d / "agents" / f"agent_{i}.jsonl") if r["t"] > 1]
        rtts += [r["env_rtt_s"]["p50"] for r in reps]
        cpu.append(sum(r["cpu_s"] for r in reps) / len({r["t"] for r in reps}))
        d = run_train(tmp, f"train10-{k}", 10, T)
        m = _lines(d / "metrics.jsonl")
        train_it.append(statistics.median(r["wall_time"] for r in m[1:] or m))
    pp_after = pingpong()
    ring_floor = min(run_floor("ring", 10, 1000)["per_round_s"] for _ in range(2))
    env_floor = min(run_floor("env", 11, 1000)["per_round_s"] for _ in range(2))
    rounds = json.loads((tmp / "launch10-0" / "metrics.jsonl").read_text().splitlines()[-1])["messages_per_agent"] / 2
    it_floor = rounds * ring_floor + 21 * env_floor

    # Gram mode: L rounds per iteration instead of K_lambda * L
    d = run_launch(tmp, "gram10", 10, T, {"consensus": "gram"})
    gram_launch = statistics.median(r["wall_time"] for r in _lines(d / "metrics.jsonl")[1:])
    d = run_train(tmp, "gramtrain10", 10, T, {"consensus": "gram"})
    gram_train = statistics.median(r["wall_time"] for r in _lines(d / "metrics.jsonl")[1:])

    cores = os.cpu_count()
    load = os.getloadavg()
    lines.append("## Multi-process runtime over Zenoh (`momarl launch`)\n")
    lines.append(f"Measured {time.strftime('%Y-%m-%d %H:%M')} on {platform.machine()} with {cores} cores "
                 f"(load average at the end {load[0]:.1f}, other work shares the cores), Python "
                 f"{platform.python_version()}, loopback TCP, default parameters (ring, kappa = 1, Algorithm 2 with "
                 f"K_lambda = 10, L = 40, ratio consensus, E = 20 episodes of H = 20 steps), {T} iterations per run.\n")
    lines.append("Command: `/work/venv/bin/python -m benchmarks.bench_zenoh" + (
        f" --iterations {T}" if T != 3 else "") + "`\n")
    lines.append("### Messages and bytes per agent per iteration\n")
    lines.append("| N processes | agent-to-agent msgs / agent | bytes / agent | env msgs / agent (sent) | "
                 "env bytes / agent | env-server msgs | wall / iteration |")
    lines.append("|---|---|---|---|---|---|---|")
    for n, msgs, byts, em, eb, es, w in size_rows:
        lines.append(f"| {n} | {msgs:.0f} | {byts:,.0f} | {em:.0f} | {eb:,.0f} | {es} | {w:.2f} s |")
    lines.append("\nPer agent the counts are constant in N (degree 2): one message per neighbour per round "
                 "(kappa * relay_repeats relay rounds + K_lambda * L consensus rounds) and one action message per "
                 "env step (H + 1 per iteration, all E episodes batched); bytes include the envelope. "
                 "Wall time grows with N because all N + 1 processes share the cores.\n")
    lines.append("### Wall time per iteration, N = 10\n")
    lines.append("| runtime | per iteration (median of iterations 2..T, best of repeats) |")
    lines.append("|---|---|")
    lines.append(f"| in-process `momarl train` | {min(train_it):.3f} s |")
    lines.append(f"| `momarl launch` (11 processes) | {min(launch_it):.3f} s ({min(launch_it) / min(train_it):.1f}x) |")
    lines.append(f"| in-process, `--consensus gram` (L rounds) | {gram_train:.3f} s |")
    lines.append(f"| `momarl launch`, `--consensus gram` | {gram_launch:.3f} s ({gram_launch / gram_train:.1f}x) |")
    lines.append(f"| transport floor: {rounds:.0f} bare ring rounds + 21 bare env steps, 11 processes (see below) | "
                 f"{it_floor:.3f} s ({it_floor / min(train_it):.1f}x) |")
    lines.append(f"\nCPU of the 10 agent processes per iteration (all threads): {statistics.median(cpu):.2f} s, "
                 f"i.e. the {cores} cores are mostly busy; every consensus round is a synchronous exchange "
                 "with both neighbours, so an iteration costs K_lambda * L sequential rounds.\n")
    lines.append("### Env-step round trip vs raw Zenoh ping-pong\n")
    lines.append("| what | p50 |")
    lines.append("|---|---|")
    lines.append(f"| raw Zenoh ping-pong, 2 processes, same session settings, before the runs | {ms(pp['p50_s'])} "
                 f"(p90 {ms(pp['p90_s'])}) |")
    lines.append(f"| the same, after the runs | {ms(pp_after['p50_s'])} (p90 {ms(pp_after['p90_s'])}) |")
    rtt = statistics.median(rtts)
    lines.append(f"| env step seen by an agent, N = 10 (median of per-agent p50) | {ms(rtt)} "
                 f"({rtt / min(pp['p50_s'], pp_after['p50_s']):.1f}x the ping-pong) |")
    lines.append(f"| floor: bare env step, 1 server + 10 processes, 128-byte messages, no env, no validation | "
                 f"{ms(env_floor)} |")
    lines.append(f"| floor: bare ring round, 10 processes, 128 bytes to both neighbours | {ms(ring_floor)} |")
    lines.append("\nThe env step includes waiting for the slowest of the 10 agents' actions, the joint step and "
                 "10 replies, with 11 processes on the cores.\n")
    lines.append("### Start-up, N = 10\n")
    lines.append(f"- spawn to every agent ready (ready.json): {min(startups):.2f} s (runs: "
                 + ", ".join(f"{x:.2f}" for x in startups) + ")")
    lines.append(f"- spawn to the first env step: {min(first_steps):.2f} s (runs: "
                 + ", ".join(f"{x:.2f}" for x in first_steps) + ")")
    lines.append("\nMostly Python start-up and imports (~0.4 s of CPU per process, 11 processes on "
                 f"{cores} cores); Zenoh session open and the liveliness handshake take milliseconds.\n")
    lines += security_section(tmp, args.security_n, T, args.security_repeats)
    text = "\n".join(lines)
    print(text)
    if args.output:
        args.output.write_text(text + "\n")
    np.save(tmp / "done.npy", np.zeros(1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
