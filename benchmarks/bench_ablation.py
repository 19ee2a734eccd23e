"""Ablation: the defaults against the paper, one deviation switched back at a time (N = 10 ring, paper setting).

Configurations (CONFIGS below), all but paper_critic_K with the same sample budget (T = 300 iterations of 10
critic + 10 actor episodes of H = 20 steps):
  default            AlgorithmParams defaults
  no_trust_region    max_policy_kl = "off" (the plain update (18))
  critic_reset       critic_warm_start = False (Algorithm 1 restarts from w = 0 every iteration)
  constant_eta_w     eta_w_schedule = "constant" (the paper's fixed TD rate)
  metropolis         consensus_protocol = "metropolis" (plain averaging with the weights (16))
  own_lambda         lambda_consensus = False (update (17) on each agent's own lambda_{i,t-1})
  no_baseline        actor_baseline = "none" (the actor estimate (14) as printed, without a baseline)
  paper              the `paper` preset: all six switched back (its policy is theta_T-hat)
  paper_critic_K     the paper preset with K = 40, 160, 640 critic episodes per iteration (more samples for the
                     critic it restarts from w = 0 every iteration)

Per run: the in-process engine (DistributedEngine), then J^m of theta_0, theta_T (the last iterate) and
theta_T-hat (Algorithm 3's output) by Monte Carlo (500 episodes, the evaluation seed of `momarl train`).
A seed counts as collapsed if the final policy of some agent puts > 0.9 on "stay" at its start node, or the
mean over objectives of J(theta_T) is below that of J(theta_0).

Runs are cached one JSON file per (config, seed) under benchmarks/results/ablation_runs/, so the table can
be built up over several invocations (`--configs`, `--seeds`) and rendered from the cache (`--render-only`).

    nice -n 10 python -m benchmarks.bench_ablation --seeds 5                     # all configurations
    nice -n 10 python -m benchmarks.bench_ablation --seeds 5 --configs default,paper
    python -m benchmarks.bench_ablation --seeds 5 --render-only
    python -m benchmarks.bench_ablation --quick                                   # smoke test
    python -m benchmarks.bench_ablation --cost                                    # the critic budgets' cost
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from benchmarks._common import RESULTS, command_line, machine_info, machine_line, md_table, mean_ci95, publish
from momarl.agent_node.runtime.envs import PathNetworkConfig
from momarl.coordinator_free.params import PRESETS, AlgorithmParams
from momarl.coordinator_free.policy import softmax_policy
from momarl.env_server.rollout import monte_carlo_returns
from momarl.launch.engine import DistributedEngine

try:
    from momarl.env_server.factory import build_env
except ImportError:  # before the factory moved
    from momarl.agent_node.runtime.config import build_env

NAME = "bench_ablation"
N_AGENTS = 10
EVAL_EPISODES = 500
STAY_PROB = 0.9

CONFIGS: dict[str, tuple[dict, str]] = {
    "default": ({}, "AlgorithmParams defaults"),
    "no_trust_region": (dict(max_policy_kl="off"), "max_policy_kl = off: the plain update (18)"),
    "critic_reset": (dict(critic_warm_start=False), "critic_warm_start = False: w = 0 every iteration"),
    "constant_eta_w": (dict(eta_w_schedule="constant"), "eta_w_schedule = constant (eta_w = 0.2)"),
    "metropolis": (dict(consensus_protocol="metropolis"), "consensus_protocol = metropolis (weights (16))"),
    "own_lambda": (dict(lambda_consensus=False), "lambda_consensus = False: (17) on each agent's own lambda"),
    "no_baseline": (dict(actor_baseline="none"), "actor_baseline = none: (14) as printed, Q-hat uncentred"),
    "paper": (dict(PRESETS["paper"]), "the paper preset: all six switched back, output theta_T-hat"),
    # The printed algorithm with more samples for its restarted critic (critic_episodes; B = 10 actor episodes).
    **{f"paper_critic_{k}": ({**PRESETS["paper"], "critic_episodes": k},
                             f"the paper preset with {k} critic episodes per iteration (K = {k * 19} TD samples)")
       for k in (40, 160, 640)},
}


def run_one(env, config: str, seed: int, iterations: int | None) -> dict:
    overrides = dict(CONFIGS[config][0])
    if iterations is not None:
        overrides["iterations"] = iterations
    params = AlgorithmParams(**overrides)
    eng = DistributedEngine(env, params, seed)
    theta0 = eng.theta()
    start = time.perf_counter()
    scales = []
    for t in range(1, params.iterations + 1):
        eng.run_iteration(t)
        scales.append([a.last_report.step_scale for a in eng.agents])
    wall = time.perf_counter() - start
    eval_seed = seed + 1_000_003  # as `momarl train`'s final evaluation

    def mc(theta):
        return monte_carlo_returns(env, theta, EVAL_EPISODES, None, eval_seed)

    theta_t, theta_h = eng.theta(), eng.theta_at_t_hat()
    r0, rt, rh = mc(theta0), mc(theta_t), mc(theta_h)
    s0 = env.initial_states()
    stay = softmax_policy(theta_t)[np.arange(env.n_agents), s0, 0]
    scales = np.asarray(scales)
    return {
        "config": config, "seed": seed, "iterations": params.iterations, "wall_s": wall,
        "t_hat": eng.agents[0].t_hat,
        "J0": r0["mean"].tolist(), "J_T": rt["mean"].tolist(), "J_T_se": rt["stderr"].tolist(),
        "J_T_hat": rh["mean"].tolist(), "J_T_hat_se": rh["stderr"].tolist(),
        "stay_prob_at_start": stay.tolist(),
        "collapsed": bool(stay.max() > STAY_PROB or rt["mean"].mean() < r0["mean"].mean()),
        "clipped_fraction": float(np.mean(scales < 1.0)),
        "clipped_fraction_first_20": float(np.mean(scales[:20] < 1.0)),
        "params": {k: v for k, v in vars(params).items()},
        "command": command_line(),
    }


# What a run recorded before a field existed did: the plain update (18), (17) on each agent's own lambda, (14)
# without a baseline.
BEFORE_THE_FIELD = {"max_policy_kl": "off", "lambda_consensus": False, "actor_baseline": "none"}


def cache_path(config: str, seed: int, quick: bool) -> Path:
    return RESULTS / ("quick" if quick else "") / "ablation_runs" / f"{config}-s{seed}.json"


def cached(config: str, seed: int, quick: bool) -> dict | None:
    """The cached run if it ran with the configuration's parameters of today's code (a changed default, or a new
    field, makes it stale)."""
    path = cache_path(config, seed, quick)
    if not path.exists():
        return None
    r = json.loads(path.read_text())
    for k, v in BEFORE_THE_FIELD.items():
        r.get("params", {}).setdefault(k, v)
    if r.get("params", {}).get("max_policy_kl", "off") is None:  # the trust region's "off" was once spelled None
        r["params"]["max_policy_kl"] = "off"
    want = json.loads(json.dumps(vars(AlgorithmParams(**{**CONFIGS[config][0], "iterations": r["iterations"]}))))
    have = r.get("params", {})
    return r if all(have.get(k) == v for k, v in want.items()) else None  # lambda_init None: absent in old runs


def fmt_ci(values) -> str:
    m, h = mean_ci95(values)
    return f"{m:.3f} ± {h:.3f}" if len(values) > 1 else f"{m:.3f}"


def render(results: list[dict], configs: list[str], seeds: list[int], cmd: str, info: dict, total: float) -> str:
    rows = []
    for c in configs:
        rs = [r for r in results if r["config"] == c]
        if not rs:
            continue
        jt, jh = np.array([r["J_T"] for r in rs]), np.array([r["J_T_hat"] for r in rs])
        rows.append([f"`{c}`", len(rs)]
                    + [fmt_ci(jt[:, m]) for m in range(jt.shape[1])] + [fmt_ci(jt.mean(axis=1))]
                    + [fmt_ci(jh[:, m]) for m in range(jh.shape[1])] + [fmt_ci(jh.mean(axis=1))]
                    + [f"{sum(r['collapsed'] for r in rs)}/{len(rs)}",
                       f"{float(np.mean([r['clipped_fraction_first_20'] for r in rs])):.2f}",
                       f"{float(np.mean([r['wall_s'] for r in rs])):.0f}"])
    head = (["config", "seeds"] + [f"J^{m + 1}(θ_T)" for m in range(3)] + ["mean J(θ_T)"]
            + [f"J^{m + 1}(θ_T̂)" for m in range(3)] + ["mean J(θ_T̂)"]
            + ["collapsed", "steps clipped, t ≤ 20", "training wall [s]"])
    per_seed = [[f"`{r['config']}`", r["seed"], " / ".join(f"{x:.3f}" for x in r["J0"]),
                 " / ".join(f"{x:.3f}" for x in r["J_T"]), " / ".join(f"{x:.3f}" for x in r["J_T_hat"]),
                 r["t_hat"], f"{max(r['stay_prob_at_start']):.2f}", "yes" if r["collapsed"] else "no"]
                for r in results]
    desc = "\n".join(f"- `{c}`: {CONFIGS[c][1]}" for c in configs)
    it = results[0]["iterations"] if results else "?"
    return "\n".join([
        "Runs produced by: " + ", ".join(f"`{c}`" for c in dict.fromkeys(r.get("command", "?") for r in results))
        + ".",
        "",
        f"Table: `{cmd}` (this invocation {total / 60:.1f} min; runs are cached per config and seed; training wall "
        "times are under the load of the moment, other engineers' jobs included).",
        "",
        machine_line(info),
        "",
        f"N = {N_AGENTS} ring, kappa = 1, starts b1..b5, b1..b5, T = {it}, 10 critic + 10 actor episodes of H = 20 per "
        f"iteration (the same samples for every row), seeds {seeds[0]}..{seeds[-1]}. J^m by Monte Carlo "
        f"({EVAL_EPISODES} episodes per policy, standard error about 0.02-0.03); mean ± 95% CI over seeds (t "
        f"quantile). Collapsed: some agent's π(stay | start node) > {STAY_PROB} in θ_T, or mean J(θ_T) below "
        "mean J(θ_0). θ_T is the last iterate, θ_T̂ Algorithm 3's uniformly drawn output (the same T̂ for every "
        "configuration of a seed).",
        "",
        desc,
        "",
        md_table(head, rows),
        "",
        "<details><summary>per seed</summary>",
        "",
        md_table(["config", "seed", "J(θ_0)", "J(θ_T)", "J(θ_T̂)", "T̂", "π(stay, start node), largest agent",
                  "collapsed"], per_seed),
        "",
        "</details>",
    ])


COST_BUDGETS = (("paper", 10), ("paper_critic_40", 40), ("paper_critic_160", 160), ("paper_critic_640", 640))
COST_ITERATIONS = 3


def cost_of(env, config: str, seed: int = 0) -> dict:
    """The first COST_ITERATIONS iterations of a configuration: process CPU time and bytes per agent of each, joint
    env steps, and the critic's distinct feature keys per agent after the last (the paper preset restarts it every
    iteration: the keys one iteration's samples reach)."""
    eng = DistributedEngine(env, AlgorithmParams(**{**CONFIGS[config][0], "iterations": COST_ITERATIONS}), seed)
    cpu, recs = [], []
    for t in range(1, COST_ITERATIONS + 1):
        c0 = time.process_time()
        recs.append(eng.run_iteration(t))
        cpu.append(time.process_time() - c0)
    p = eng.params
    return {"config": config, "critic_episodes": p.critic_episodes, "td_samples": p.critic_episodes * (p.horizon - 1),
            "env_steps": [r.samples for r in recs], "cpu_s": cpu, "bytes_per_agent": [r.bytes_per_agent for r in recs],
            "messages_per_agent": [r.messages_per_agent for r in recs],
            "critic_keys": [a.critic.n_keys for a in eng.agents]}


def render_cost(rows: list[dict], cmd: str, info: dict, d_i: int) -> str:
    table = [[r["critic_episodes"], f"{r['td_samples']:,}", f"{int(np.median(r['env_steps'])):,}",
              f"{min(r['cpu_s']):.2f}-{max(r['cpu_s']):.2f}", f"{int(np.median(r['bytes_per_agent'])):,}",
              f"{int(np.median(r['messages_per_agent']))}", f"{int(np.median(r['critic_keys'])):,}"] for r in rows]
    return "\n".join([
        f"Command: `{cmd}`", "", machine_line(info), "",
        f"N = {N_AGENTS} ring, the paper preset with each critic budget, seed 0, iterations 1..{COST_ITERATIONS} "
        f"(in-process engine; CPU = this process's CPU time per iteration; B = 10 actor episodes throughout).", "",
        md_table(["critic episodes / iteration", "TD samples K per agent", "joint env steps / it.", "CPU s / it.",
                  "bytes / agent / it.", "messages / agent / it.",
                  f"distinct critic keys per agent after it. {COST_ITERATIONS} (median; of d_i = {d_i:,})"], table)])


def main_cost(quick: bool) -> int:
    info, cmd = machine_info(), command_line()
    env = build_env(PathNetworkConfig(n_agents=N_AGENTS))
    rows = [cost_of(env, c) for c, _ in (COST_BUDGETS[:2] if quick else COST_BUDGETS)]
    d_i = DistributedEngine(env, AlgorithmParams(**CONFIGS["paper"][0]), 0).agents[0].features.dim
    publish(NAME + "_cost", quick, {"benchmark": NAME + "_cost", "command": cmd, "machine": info, "rows": rows},
            render_cost(rows, cmd, info, d_i))
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=5, help="seeds 0..n-1 (default 5)")
    ap.add_argument("--configs", default=",".join(CONFIGS), help=f"comma list of {', '.join(CONFIGS)}")
    ap.add_argument("--quick", action="store_true", help="1 seed, 5 iterations (smoke test)")
    ap.add_argument("--render-only", action="store_true", help="only build the table from the cached runs")
    ap.add_argument("--rerun", action="store_true", help="ignore cached runs")
    ap.add_argument("--cost", action="store_true", help="only the cost per iteration of the paper preset's critic "
                    "budgets (10, 40, 160, 640 episodes), first iterations")
    args = ap.parse_args()
    if args.cost:
        return main_cost(args.quick)
    configs = [c for c in args.configs.split(",") if c]
    if any(c not in CONFIGS for c in configs):
        ap.error(f"unknown configuration; choose from {list(CONFIGS)}")
    quick = args.quick
    seeds = list(range(1 if quick else args.seeds))
    info, cmd = machine_info(), command_line()
    env = build_env(PathNetworkConfig(n_agents=N_AGENTS))
    start = time.perf_counter()
    if not args.render_only:
        for c in configs:
            for seed in seeds:
                path = cache_path(c, seed, quick)
                if cached(c, seed, quick) is not None and not args.rerun:
                    continue
                r = run_one(env, c, seed, 5 if quick else None)
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_text(json.dumps(r, indent=1))
                print(f"[{c}] seed {seed}: J_T {np.round(r['J_T'], 3).tolist()} J_T-hat "
                      f"{np.round(r['J_T_hat'], 3).tolist()} collapsed {r['collapsed']} ({r['wall_s']:.0f} s)",
                      flush=True)
    all_configs = list(CONFIGS)
    results = [r for c in all_configs for s in seeds if (r := cached(c, s, quick)) is not None]
    shown = [c for c in all_configs if any(r["config"] == c for r in results)]
    md = render(results, shown, seeds, cmd, info, time.perf_counter() - start)
    publish(NAME, quick, {"benchmark": NAME, "command": cmd, "machine": info, "seeds": seeds,
                          "configs": {c: CONFIGS[c][1] for c in shown}, "results": results}, md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
