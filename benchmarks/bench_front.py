"""Benchmark: measured Pareto fronts (`momarl front`) against an exact-gradient reference front.

N = 3 ring (exact evaluation on the joint MDP, 1188 reachable joint states):
  * Reference front: exact-gradient ascent on the joint MDP (coordinator_free.exact), from several starts
    theta_0 ~ N(0, s^2) (s in REF_STDS, REF_STARTS seeds each) and with many preferences: fixed weights w on
    the simplex lattice with REF_DIVISIONS divisions (theta += eta_theta sum_m w_m grad J^m, linear
    scalarisation), plus the distributed algorithm's own rule with exact quantities (lambda-hat = exact
    min-norm weights, update (17) with eta_lambda,t = 1/(t+1)^2). Each ascent runs REF_STEPS steps or until
    ||sum_m lambda_m grad J^m||^2 <= 1e-9. The front = the non-dominated final J of all of them.
  * Distributed fronts: `launch.front.run_front` with K runs of the N = 3 parameters of benchmark c (T = 600,
    40 + 40 episodes, Gram mode with the exact solver), with `--steer seeds`, `--steer init-spread` (theta_init_std
    0.1 .. 3.0) and `--steer preference` (lambda_init = the simplex-lattice points, D = 4), the same seeds.
  * Measures: hypervolume w.r.t. the stay-forever point (-5, -5, -5), the ratio HV(distributed) / HV(reference),
    IGD(distributed -> reference front), expected utility over the simplex lattice (10 divisions, 66 weights).
N = 10 default setting (optional, --n10): K runs with the defaults and init-spread, Monte Carlo evaluation.

    python -m benchmarks.bench_front [--runs 8] [--n10-runs 10] [--workers 2]
    python -m benchmarks.bench_front --quick      # smoke test: tiny settings, results/quick/
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks._common import RESULTS, command_line, machine_info, machine_line, md_table, publish
from momarl.agent_node.runtime.config import load_config
from momarl.agent_node.runtime.envs import stay_action
from momarl.coordinator_free.exact import JointMDP, evaluate
from momarl.coordinator_free.minnorm import min_norm_weights
from momarl.env_server.factory import build_env
from momarl.launch.front import FrontConfig, run_front
from momarl.launch.pareto import (
    expected_utility,
    hypervolume,
    igd,
    nondominated_mask,
    simplex_lattice,
    stay_forever_value,
)

NAME = "bench_front"
REF_DIVISIONS = 4
REF_STDS = (0.1, 3.0)
REF_STARTS = 2
REF_STEPS = 500
REF_TOL = 1e-9
ETA_THETA = 20.0
N3_PARAMS = dict(iterations=600, actor_episodes=40, critic_episodes=40, consensus="gram", gram_solver="exact")
EU_DIVISIONS = 10
REF_CACHE = RESULTS / "bench_front_reference.json"


def exact_ascent(mdp, theta0: np.ndarray, weights: np.ndarray | None, steps: int) -> dict:
    """weights None: the algorithm's rule (exact min-norm lambda-hat, update (17) with 1/(t+1)^2)."""
    m = mdp.n_objectives
    theta, lam = theta0.copy(), np.full(m, 1.0 / m)
    done = 0
    for t in range(1, steps + 1):
        ev = evaluate(mdp, theta)
        flat = ev.grad.reshape(m, -1)
        if weights is None:
            lam_hat, _ = min_norm_weights(flat @ flat.T)
            eta = 1.0 / (t + 1) ** 2
            lam = (1.0 - eta) * lam + eta * lam_hat
        else:
            lam = weights
        d = np.tensordot(lam, ev.grad, axes=1)
        done = t
        if float(np.sum(d**2)) <= REF_TOL:
            break
        theta = theta + ETA_THETA * d
    return {"J": evaluate(mdp, theta).J.tolist(), "steps": done,
            "weights": None if weights is None else weights.tolist()}


def reference_front(env, quick: bool) -> dict:
    mdp = JointMDP(env)
    n, s, a = env.n_agents, env.n_local_states, env.n_local_actions
    weights = list(simplex_lattice(env.n_objectives, 2 if quick else REF_DIVISIONS)) + [None]
    runs = []
    start = time.perf_counter()
    for std in (REF_STDS[:1] if quick else REF_STDS):
        for k in range(1 if quick else REF_STARTS):
            theta0 = std * np.random.default_rng((7, k, int(std * 1000))).standard_normal((n, s, a))
            for w in weights:
                r = exact_ascent(mdp, theta0, w, 50 if quick else REF_STEPS)
                runs.append({**r, "theta_init_std": std, "start": k})
    J = np.array([r["J"] for r in runs])
    mask = nondominated_mask(J)
    return {"runs": runs, "front": J[mask].tolist(), "wall_s": time.perf_counter() - start,
            "n_ascents": len(runs), "n_weights": len(weights) - 1}


def distributed_front(out: Path, name: str, n_agents: int, params: dict, runs: int, workers: int, steer: str,
                      front_episodes: int, quick: bool = False) -> tuple[dict, float]:
    base = load_config(None, {"env": {"n_agents": n_agents}, "params": params, "out": str(out), "run_name": name,
                              "progress": False})
    cfg = FrontConfig(base=base, runs=runs, workers=workers, steer=steer, eval_episodes=100,
                      front_episodes=front_episodes, eu_divisions=EU_DIVISIONS)
    start = time.perf_counter()
    front = run_front(cfg, log=lambda *_: None)
    wall = time.perf_counter() - start
    dest = (RESULTS / "quick" if quick else RESULTS) / "front" / name
    dest.mkdir(parents=True, exist_ok=True)
    for f in ("front.json", "front.png"):
        shutil.copy2(out / name / f, dest / f)
    return front, wall


def _n10_from_file(path: Path, command: str | None) -> dict:
    dest = RESULTS / "front" / path.parent.name
    dest.mkdir(parents=True, exist_ok=True)
    for f in ("front.json", "front.png"):
        if (path.parent / f).resolve() != (dest / f).resolve():  # already in place when given from results/
            shutil.copy2(path.parent / f, dest / f)
    return {"name": path.parent.name, "front": json.loads(path.read_text()), "wall_s": None,
            "command": command or f"python -m momarl.launch.front ... (front.json {path})"}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--runs", type=int, default=8, help="K of each N = 3 front")
    ap.add_argument("--n10-runs", type=int, default=10, help="K of the N = 10 front (0: skip)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--steers", nargs="+", default=["seeds", "init-spread", "preference"],
                    choices=["seeds", "init-spread", "preference"], help="the N = 3 fronts to measure")
    ap.add_argument("--work", type=Path, default=None, help="folder for the run directories (default: a temp dir)")
    ap.add_argument("--only-reference", action="store_true", help="compute the reference front, cache it, stop")
    ap.add_argument("--reuse-reference", action="store_true", help=f"read the cached reference ({REF_CACHE.name})")
    ap.add_argument("--n10-front", type=Path, default=None,
                    help="front.json of an N = 10 front made with `python -m momarl.launch.front` (instead of "
                         "--n10-runs)")
    ap.add_argument("--n10-command", default=None, help="the command that made --n10-front (for the doc)")
    ap.add_argument("--render-only", action="store_true",
                    help="re-render the markdown from results/bench_front.json (adding --n10-front if given)")
    args = ap.parse_args()
    if args.render_only:
        data = json.loads((RESULTS / f"{NAME}.json").read_text())
        if args.n10_front is not None:
            data["n10"] = _n10_from_file(args.n10_front, args.n10_command)
        publish(NAME, False, data, render(data))
        return 0
    info = machine_info()
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_front-"))
    env3_cfg = load_config(None, {"env": {"n_agents": 3}}).env
    env3 = build_env(env3_cfg)
    ref_pt = stay_forever_value(env3, stay_action(env3_cfg))
    weights = simplex_lattice(3, EU_DIVISIONS)

    cache = REF_CACHE if not args.quick else RESULTS / "quick" / REF_CACHE.name
    if args.reuse_reference:
        ref = json.loads(cache.read_text())
    else:
        ref = reference_front(env3, args.quick)
        cache.parent.mkdir(parents=True, exist_ok=True)
        cache.write_text(json.dumps(ref) + "\n")
        if args.only_reference:
            print(f"reference front cached in {cache}")
            return 0
    ref_J = np.array(ref["front"])
    hv_ref = hypervolume(ref_J, ref_pt)
    print(f"reference front: {len(ref_J)} points from {ref['n_ascents']} exact ascents, HV {hv_ref:.4f}, "
          f"{ref['wall_s']:.0f} s", flush=True)

    params = {"iterations": 20, "actor_episodes": 10, "critic_episodes": 10} if args.quick else N3_PARAMS
    runs = 2 if args.quick else args.runs
    rows, data_fronts = [], {}
    rows.append(["exact-gradient reference", ref["n_ascents"], len(ref_J), f"{hv_ref:.3f}", "1.000", "0.000",
                 f"{expected_utility(ref_J, weights):.4f}", f"{ref['wall_s']:.0f}"])
    for steer in args.steers:
        name = f"n3-{steer}-K{runs}"
        front, wall = distributed_front(work, name, 3, params, runs, args.workers, steer, 2000, args.quick)
        J = np.array([p["J"] for p in front["points"]])
        all_J = np.array([p["J"] for p in front["points"] + front["dominated"]])
        hv = front["hypervolume"]
        data_fronts[name] = {"front": front, "wall_s": wall, "igd": igd(J, ref_J), "hv_ratio": hv / hv_ref}
        rows.append([f"distributed, --steer {steer}", runs, len(J), f"{hv:.3f}", f"{hv / hv_ref:.3f}",
                     f"{igd(J, ref_J):.3f}", f"{expected_utility(all_J, weights):.4f}", f"{wall:.0f}"])
        print(rows[-1], flush=True)

    n10 = None
    if args.n10_front is not None:
        n10 = _n10_from_file(args.n10_front, args.n10_command)
    elif args.n10_runs > 0 and not args.quick:
        name = f"n10-default-init-spread-K{args.n10_runs}"
        front, wall = distributed_front(work, name, 10, {}, args.n10_runs, args.workers, "init-spread", 1000)
        n10 = {"name": name, "front": front, "wall_s": wall, "command": command_line()}
        print(f"N = 10: HV {front['hypervolume']:.3f}, {len(front['points'])} non-dominated, {wall:.0f} s", flush=True)

    data = {"machine": info, "command": command_line(), "reference_point": ref_pt, "reference": ref,
            "hv_reference": hv_ref, "fronts": data_fronts, "n10": n10}
    publish(NAME, args.quick, data, render(data))
    return 0


def _pts(points, digits: int = 3) -> str:
    return "; ".join(" / ".join(f"{x:.{digits}f}" for x in p) for p in points)


def _steered_by(front: dict, point: dict) -> str:
    """What made the point's run differ besides its seed: its lambda_init (--steer preference) or its spread."""
    lam = point.get("lambda_init")
    if lam is None and front["steering"]["mode"] == "preference":  # front.json from before points carried it
        lam = front["steering"]["lambda_init"][front["steering"]["seeds"].index(point["seed"])]
    if lam is not None:
        return "lambda_0 " + "/".join(f"{x:.2f}" for x in lam)
    return f"std {point['theta_init_std']:.2f}"


def render(data: dict) -> str:
    ref_pt = np.asarray(data["reference_point"])
    ref = data["reference"]
    ref_J = np.array(ref["front"])
    hv_ref = data["hv_reference"]
    weights = simplex_lattice(3, EU_DIVISIONS)
    rows = [["exact-gradient reference", ref["n_ascents"], len(ref_J), f"{hv_ref:.3f}", "1.000", "0.000",
             f"{expected_utility(ref_J, weights):.4f}", f"{ref['wall_s']:.0f}"]]
    for f in data["fronts"].values():
        front = f["front"]
        all_J = [p["J"] for p in front["points"] + front["dominated"]]
        rows.append([f"distributed, --steer {front['steering']['mode']}", front["runs"], len(front["points"]),
                     f"{front['hypervolume']:.3f}", f"{f['hv_ratio']:.3f}", f"{f['igd']:.3f}",
                     f"{expected_utility(all_J, weights):.4f}", f"{f['wall_s']:.0f}"])
    distinct: dict[tuple, int] = {}
    for p in ref_J.tolist():
        key = tuple(round(x, 2) for x in p)
        distinct[key] = distinct.get(key, 0) + 1
    md = [f"Command: `{data['command']}`" + (f"; N = 10: `{data['n10']['command']}`" if data.get("n10") else ""), "",
          machine_line(data["machine"]), "",
          f"N = 3 ring, exact evaluation; reference point = stay forever {np.round(ref_pt, 4).tolist()}; expected "
          f"utility over the simplex lattice with {EU_DIVISIONS} divisions ({len(weights)} weights). Reference "
          f"front: exact-gradient ascent (eta_theta = {ETA_THETA:g}, {REF_STEPS} steps) from "
          f"{len(REF_STDS) * REF_STARTS} starts (theta_init_std {', '.join(map(str, REF_STDS))}, {REF_STARTS} each) "
          f"with {ref['n_weights']} fixed preference weights (simplex lattice, {REF_DIVISIONS} divisions) and the "
          "algorithm's own min-norm rule. Distributed: `momarl front` with the N = 3 parameters of section c "
          "(T = 600, 40 + 40 episodes, Gram mode, exact solver), seeds 0..K-1. IGD: distributed front -> "
          "reference front (lower is better). HV ratio = HV(distributed) / HV(reference).", "",
          md_table(["front", "runs", "non-dominated", "hypervolume", "HV ratio", "IGD", "expected utility",
                    "wall s"], rows), "",
          f"Reference front: {len(ref_J)} non-dominated points, {len(distinct)} distinct at 2 decimals (J^1 / J^2 / "
          "J^3, times found): " + "; ".join(" / ".join(f"{x:.2f}" for x in k) + f" (x{c})"
                                              for k, c in sorted(distinct.items(), key=lambda kv: -kv[1]))]
    for name, f in data["fronts"].items():
        md += ["", f"`{name}` non-dominated: " + "; ".join(
            " / ".join(f"{x:.3f}" for x in p["J"]) + f" (s{p['seed']}, {_steered_by(f['front'], p)})"
            for p in f["front"]["points"])]
    n10 = data.get("n10")
    if n10 is not None:
        f = n10["front"]
        p0 = f["config"]["params"]
        md += ["", f"N = 10 default setting (ring, T = {p0['iterations']}, {p0['consensus']}, L = "
               f"{p0['consensus_rounds']}), {f['runs']} runs with --steer {f['steering']['mode']}, Monte Carlo "
               f"evaluation (common seed, 1000 episodes per policy): hypervolume {f['hypervolume']:.3f} w.r.t. "
               f"{np.round(f['reference_point'], 3).tolist()}, {len(f['points'])} non-dominated, expected utility "
               f"{f['expected_utility']:.4f}" + (f", {n10['wall_s']:.0f} s wall." if n10.get("wall_s") else "."), "",
               md_table(["seed", "theta_init_std", "J^1 ± SE", "J^2 ± SE", "J^3 ± SE", "non-dominated"],
                        [[p["seed"], f"{p['theta_init_std']:.2f}"]
                         + [f"{j:.3f} ± {se:.3f}" for j, se in zip(p["J"], p["J_se"], strict=True)]
                         + [nd] for nd, group in (("yes", f["points"]), ("no", f["dominated"])) for p in group])]
    md += ["", "Plots: `benchmarks/results/front/<front>/front.png` (front.json beside it; its policy paths point "
           "into the run directories, which are not kept)."]
    return "\n".join(md)


if __name__ == "__main__":
    sys.exit(main())
