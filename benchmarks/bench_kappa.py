"""The kappa study (issue 31, item 3): what the kappa-hop neighbourhood costs and what it loses.

(a) Truncation error, exact. For small N on a line and a ring, at the uniform policy, at random policies and
    at a policy trained by the distributed algorithm (defaults, kappa = 1): for every kappa = 0 .. diameter,
    ||grad_{theta_i} J_app,i^m - grad_{theta_i} J^m||_2 of Theorem 1 (9) for every agent i and objective m, on
    the reachable joint MDP (coordinator_free.exact.truncation_error), against the bound
    sqrt(2) R / (1 - gamma^m)^2 (gamma^m)^(kappa+1) (coordinator_free.exact.truncation_bound; R = the env's
    reward bound). kappa = 0 (N_i^0 = {i}) is below the paper's kappa >= 1 and shown as a reference.
(b) Learning. N = 10 ring, in-process engine, the default AlgorithmParams with only kappa changed: final J
    (Monte Carlo, 500 episodes, as `momarl train` scores it) per objective and their mean, with 95 % intervals
    over seeds; messages and bytes per agent per iteration; per-agent CPU per iteration (thread CPU time spent
    inside each agent's iteration generator, the env server excluded); d_i = |S_{N_i^kappa}| |A_i| and the
    critic keys actually stored (the critic is a sparse store: memory grows with the keys visited, not d_i).

Prints markdown; writes nothing unless told (--json FILE, --figure FILE). Never touches docs/ by itself.

    python -m benchmarks.bench_kappa truncation [--sizes 4 5] [--graphs line ring] [--random-policies 2]
    python -m benchmarks.bench_kappa learning [--agents 10] [--kappas 0 1 2 3] [--seeds 0 1 2] [--iterations 150]
        [--critic-episodes C]
    python -m benchmarks.bench_kappa all ... --json out.json --figure docs/kappa_truncation.png
    python -m benchmarks.bench_kappa report --from out.json [more.json ...] [--figure FILE]
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time

import numpy as np

from benchmarks._common import command_line, fmt_ci, machine_info, machine_line, md_table, mean_ci95

# ------------------------------------------------------------------------------------------- (a) truncation


def trained_theta(env, iterations: int, seed: int) -> np.ndarray:
    """theta after `iterations` of the distributed algorithm at the defaults (kappa = 1), in-process."""
    from momarl.coordinator_free.params import AlgorithmParams
    from momarl.launch.engine import DistributedEngine

    eng = DistributedEngine(env, AlgorithmParams(iterations=iterations), seed=seed)
    for t in range(1, iterations + 1):
        eng.run_iteration(t)
    return eng.theta()


def truncation_case(n: int, graph: str, random_policies: int, train_iterations: int) -> dict:
    """Every policy of one (N, graph): errors (kappa, M, N), gradient norms (M, N), bounds (kappa, M)."""
    from momarl.agent_node.runtime.envs import PathNetworkConfig
    from momarl.coordinator_free.exact import JointMDP, evaluate, truncation_bound, truncation_error
    from momarl.coordinator_free.graph import diameter, eccentricity
    from momarl.env_server.factory import build_env

    env = build_env(PathNetworkConfig(n_agents=n, graph=graph))
    shape = (n, env.n_local_states, env.n_local_actions)
    t0 = time.perf_counter()
    mdp = JointMDP(env, max_joint_states=1_000_000, max_transitions=100_000_000)
    build_s = time.perf_counter() - t0
    diam = diameter(env.graph)
    kappas = list(range(0, diam + 1))
    policies: list[tuple[str, np.ndarray]] = [("uniform", np.zeros(shape))]
    rng = np.random.default_rng(12345)
    policies += [(f"random {k}", rng.standard_normal(shape)) for k in range(random_policies)]
    if train_iterations > 0:
        t1 = time.perf_counter()
        policies.append((f"trained (T = {train_iterations})", trained_theta(env, train_iterations, seed=0)))
        train_s = time.perf_counter() - t1
    else:
        train_s = 0.0
    out = {"N": n, "graph": graph, "diameter": diam, "joint_states": int(mdp.n_states), "transitions": int(mdp.nnz),
           "build_s": build_s, "train_s": train_s, "kappas": kappas, "reward_bound": float(env.reward_bound),
           "gamma": mdp.gamma.tolist(), "eccentricity": [eccentricity(env.graph, i) for i in range(n)],
           "bound": [truncation_bound(mdp.gamma, env.reward_bound, k).tolist() for k in kappas], "policies": []}
    for name, theta in policies:
        t1 = time.perf_counter()
        ev = evaluate(mdp, theta)
        gnorm = np.sqrt((ev.grad**2).sum(axis=(2, 3)))  # (M, N)
        errs = np.stack([truncation_error(mdp, theta, k) for k in kappas])  # (K, M, N)
        out["policies"].append({"policy": name, "J": ev.J.tolist(), "grad_norm": gnorm.tolist(),
                                "error": errs.tolist(), "seconds": time.perf_counter() - t1})
    del mdp
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out


def _sci(x: float) -> str:
    return "0" if x == 0.0 else f"{x:.2e}"


def truncation_markdown(cases: list[dict], skipped: list[str]) -> str:
    lines = []
    for c in cases:
        lines.append(f"**N = {c['N']}, {c['graph']}** (diameter {c['diameter']}; {c['joint_states']} reachable joint "
                     f"states, {c['transitions']} transitions, built in {c['build_s']:.1f} s; R = {c['reward_bound']}, "
                     f"gamma = {c['gamma']})")
        lines.append("")
        headers = ["policy", "kappa", "max_i,m error", "median_i,m error", "max_i,m error / ||grad_i J^m||",
                   "agents with error 0 (N_i^kappa = all)", "bound (9)", "max error / bound", "decay vs kappa - 1"]
        rows = []
        for p in c["policies"]:
            err = np.asarray(p["error"])  # (K, M, N)
            gn = np.asarray(p["grad_norm"])  # (M, N)
            prev = None
            for k_idx, k in enumerate(c["kappas"]):
                e = err[k_idx]
                rel = np.where(gn > 0, e / np.where(gn > 0, gn, 1.0), 0.0)
                bound = float(np.max(c["bound"][k_idx]))
                emax = float(e.max())
                n_zero = int(np.sum(np.all(e == 0.0, axis=0)))
                decay = "" if prev is None or prev == 0.0 or emax == 0.0 else f"x {emax / prev:.1e}"
                rows.append([p["policy"], k, _sci(emax), _sci(float(np.median(e))), _sci(float(rel.max())),
                             f"{n_zero}/{c['N']}", f"{bound:.1f}", _sci(emax / bound), decay])
                prev = emax
        lines.append(md_table(headers, rows))
        lines.append("")
    for s in skipped:
        lines.append(f"- {s}")
    return "\n".join(lines)


def truncation_figure(cases: list[dict], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from momarl.coordinator_free.exact import truncation_bound

    colours = {n: f"C{k}" for k, n in enumerate(sorted({c["N"] for c in cases}))}
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.4), sharey=True)
    for ax, graph in zip(axes, ("line", "ring"), strict=True):
        sel = [c for c in cases if c["graph"] == graph]
        kmax = max((max(c["kappas"]) for c in sel), default=1)
        for c in sel:
            kappas = np.asarray(c["kappas"])
            for p in c["policies"]:
                e = np.asarray(p["error"]).max(axis=(1, 2))
                keep = e > 0
                if p["policy"].startswith("trained"):
                    style, marker = "-", "o"
                elif p["policy"] == "uniform":
                    style, marker = "--", "s"
                else:
                    style, marker = ":", "^"
                ax.plot(kappas[keep], e[keep], style, marker=marker, ms=4, color=colours[c["N"]],
                        label=f"N={c['N']} {p['policy']}")
        if sel:
            ks = np.arange(0, kmax + 1)
            c = sel[0]
            b = [float(np.max(truncation_bound(c["gamma"], c["reward_bound"], int(k)))) for k in ks]
            ax.plot(ks, b, "k-", lw=2, label="bound (9): √2 R γ^(κ+1) / (1−γ)²")
        ax.set_yscale("log")
        ax.set_xticks(range(0, kmax + 1))
        ax.set_xlabel("κ (0: own state only, below the paper's κ ≥ 1)")
        ax.set_title(f"{graph}: max over agents i and objectives m\n(exactly 0 once N_i^κ holds every agent: "
                     "not drawn)", fontsize=9)
        ax.axhspan(1e-18, 1e-15, color="0.85", zorder=0)
        ax.text(0.02, 3e-17, "round-off level of the exact computation", fontsize=7, color="0.3",
                transform=ax.get_yaxis_transform())
        ax.set_ylim(1e-18, 1e4)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("‖∇_θi J_app,i^m − ∇_θi J^m‖₂ (exact)")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=7.5, frameon=False)
    fig.suptitle("Truncation error of the κ-hop gradient (8) against Theorem 1, exact joint MDP "
                 f"(R = {cases[0]['reward_bound']}, γ = {cases[0]['gamma'][0]})", fontsize=10)
    fig.tight_layout(rect=(0, 0.14, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --------------------------------------------------------------------------------------------- (b) learning


def _timed(gen, acc: np.ndarray, i: int):
    """Forward a DistributedAgent iteration generator unchanged, adding the thread CPU time spent inside it."""
    c = time.thread_time()
    try:
        req = next(gen)
        acc[i] += time.thread_time() - c
        while True:
            resp = yield req
            c = time.thread_time()
            req = gen.send(resp)
            acc[i] += time.thread_time() - c
    except StopIteration as stop:
        acc[i] += time.thread_time() - c
        return stop.value


def _timed_method(agent, acc: np.ndarray):
    plain = type(agent).iteration
    return lambda t: _timed(plain(agent, t), acc, agent.id)


def learning_run(n: int, kappa: int, seed: int, iterations: int, eval_episodes: int,
                 critic_episodes: int | None = None) -> dict:
    from momarl.agent_node.runtime.envs import PathNetworkConfig
    from momarl.coordinator_free.params import AlgorithmParams
    from momarl.env_server.factory import build_env
    from momarl.launch.engine import DistributedEngine
    from momarl.launch.run import final_evaluation

    env = build_env(PathNetworkConfig(n_agents=n, graph="ring"))
    params = AlgorithmParams(kappa=kappa, iterations=iterations)
    if critic_episodes is not None:
        params = AlgorithmParams(kappa=kappa, iterations=iterations, critic_episodes=critic_episodes)
    eng = DistributedEngine(env, params, seed=seed)
    theta0 = eng.theta()
    cpu = np.zeros(n)
    for a in eng.agents:  # instance attribute: the engine calls a.iteration(t), now timed, same bits
        a.iteration = _timed_method(a, cpu)
    recs = []
    t0 = time.perf_counter()
    for t in range(1, iterations + 1):
        recs.append(eng.run_iteration(t))
    wall = time.perf_counter() - t0
    out = {"N": n, "kappa": kappa, "seed": seed, "critic_episodes": params.critic_episodes, "iterations": iterations,
           "wall_s": wall,
           "cpu_per_agent_per_iteration_s": float(cpu.mean() / iterations),
           "cpu_max_agent_per_iteration_s": float(cpu.max() / iterations),
           "messages_per_agent": float(np.mean([r.messages_per_agent for r in recs])),
           "bytes_per_agent": float(np.mean([r.bytes_per_agent for r in recs])),
           "d_i": int(eng.agents[0].features.dim), "members": len(eng.agents[0].members),
           "critic_keys_mean": float(np.mean([a.critic.n_keys for a in eng.agents])),
           "critic_keys_max": int(max(a.critic.n_keys for a in eng.agents)),
           "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
           "j_estimate_first": recs[0].j_mean, "j_estimate_last": recs[-1].j_mean}
    if eval_episodes > 0:
        out["final_J"] = final_evaluation(env, eng.theta(), eval_episodes, seed + 1_000_003)["mean"]
        out["initial_J"] = final_evaluation(env, theta0, eval_episodes, seed + 1_000_003)["mean"]
    return out


def learning_markdown(runs: list[dict], n: int) -> str:
    from momarl.coordinator_free.params import AlgorithmParams

    p = AlgorithmParams()  # the defaults; a run records its own critic budget

    def key(r):  # pooled files may differ in T or the critic budget
        return r["kappa"], r["iterations"], r.get("critic_episodes", p.critic_episodes)

    groups = sorted({key(r) for r in runs})
    head = ["kappa", "critic episodes / it.", "|N_i^kappa|", "d_i = |S_N| |A_i| (per objective)",
            "critic keys stored at T (mean / max agent)",
            "TD updates per stored key", "messages / agent / it.", "bytes / agent / it.",
            "agent CPU / it. [ms] (mean / max agent)", "peak RSS, whole process [MB]", "seeds", "T"]
    rows = []
    for g in groups:
        k, t, n_c = g
        rs = [r for r in runs if key(r) == g]
        keys = float(np.mean([r["critic_keys_mean"] for r in rs]))
        updates = t * n_c * (p.horizon - 1)
        rows.append([k, n_c, rs[0]["members"], f"{rs[0]['d_i']:,}",
                     f"{keys:,.0f} / {max(r['critic_keys_max'] for r in rs):,}", f"{updates / keys:.1f}",
                     f"{np.mean([r['messages_per_agent'] for r in rs]):.1f}",
                     f"{np.mean([r['bytes_per_agent'] for r in rs]):,.0f}",
                     f"{1e3 * np.mean([r['cpu_per_agent_per_iteration_s'] for r in rs]):.1f} / "
                     f"{1e3 * np.mean([r['cpu_max_agent_per_iteration_s'] for r in rs]):.1f}",
                     f"{max(r['peak_rss_mb'] for r in rs):.0f}", ",".join(str(r["seed"]) for r in rs),
                     rs[0]["iterations"]])
    lines = [f"N = {n} ring, default AlgorithmParams with kappa (and where shown the critic budget) changed; "
             "in-process engine.", "",
             md_table(head, rows), ""]
    scored = [r for r in runs if "final_J" in r]
    if scored:
        m = len(scored[0]["final_J"])
        head = ["kappa", "critic episodes / it.", "seeds", "T", *[f"final J^{j + 1} (95 % CI)" for j in range(m)],
                "mean over objectives (95 % CI)", "initial J, mean over objectives (95 % CI)",
                "seeds ending below start: in the mean / in some objective"]
        rows = []
        for g in groups:
            k, t, n_c = g
            rs = [r for r in scored if key(r) == g]
            if not rs:
                continue
            fj = np.asarray([r["final_J"] for r in rs])
            ij = np.asarray([r["initial_J"] for r in rs])
            cells = [fmt_ci(*mean_ci95(fj[:, j])) for j in range(m)]
            below = int(np.sum(fj.mean(axis=1) < ij.mean(axis=1)))
            below_any = int(np.sum(np.any(fj < ij, axis=1)))
            rows.append([k, n_c, len(rs), t, *cells, fmt_ci(*mean_ci95(fj.mean(axis=1))),
                         fmt_ci(*mean_ci95(ij.mean(axis=1))), f"{below}/{len(rs)} / {below_any}/{len(rs)}"])
        lines += [md_table(head, rows), ""]
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------------------ main


def report(args) -> int:
    """The markdown (and figure) of one or more --json files; learning runs and truncation cases are pooled."""
    if not args.source:
        print("error: report needs --from FILE [FILE ...] (--json files of earlier runs)", file=sys.stderr)
        return 2
    parts = []
    for path in args.source:
        try:
            with open(path) as f:
                parts.append(json.load(f))
        except (OSError, ValueError) as e:
            print(f"error: cannot read {path}: {e}", file=sys.stderr)
            return 2
    md = []
    for d in parts:
        md += [f"Command: `{d['command']}`", "", machine_line(d["machine"]), ""]
    cases = [c for d in parts for c in d.get("truncation", {}).get("cases", [])]
    skipped = [x for d in parts for x in d.get("truncation", {}).get("skipped", [])]
    runs = [r for d in parts for r in d.get("learning", [])]
    if cases or skipped:
        md += ["### (a) Truncation error of the kappa-hop gradient against Theorem 1 (exact)", "",
               truncation_markdown(cases, skipped), ""]
        if args.figure and cases:
            truncation_figure(cases, args.figure)
    if runs:
        md += ["### (b) Learning against kappa", "", learning_markdown(runs, runs[0]["N"])]
    print("\n".join(md))
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("part", choices=("truncation", "learning", "all", "report"),
                    help="report: re-print the markdown (and --figure) from a --json file of an earlier run")
    ap.add_argument("--from", dest="source", nargs="+", help="report: the --json file(s) to read")
    ap.add_argument("--sizes", type=int, nargs="+", default=[4, 5])
    ap.add_argument("--graphs", nargs="+", default=["line", "ring"], choices=("line", "ring"))
    ap.add_argument("--random-policies", type=int, default=2)
    ap.add_argument("--train-iterations", type=int, default=300, help="T of the trained policy (0: none)")
    ap.add_argument("--agents", type=int, default=10)
    ap.add_argument("--kappas", type=int, nargs="+", default=[0, 1, 2, 3])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--iterations", type=int, default=150, help="T of each learning run")
    ap.add_argument("--critic-episodes", type=int, help="critic episodes per iteration (default: AlgorithmParams')")
    ap.add_argument("--eval-episodes", type=int, default=500, help="final Monte Carlo evaluation (0: costs only)")
    ap.add_argument("--json", help="write the raw results here")
    ap.add_argument("--figure", help="write the truncation figure here (PNG)")
    args = ap.parse_args()
    if any(s < 2 for s in args.sizes) or args.agents < 2 or any(k < 0 for k in args.kappas):
        print("error: sizes and --agents must be >= 2, kappas >= 0", file=sys.stderr)
        return 2
    if args.part == "report":
        return report(args)
    info = machine_info()
    start = time.perf_counter()
    data: dict = {"command": command_line(), "machine": info}
    md = [f"Command: `{command_line()}`", "", machine_line(info), ""]
    if args.part in ("truncation", "all"):
        cases, skipped = [], []
        for n in args.sizes:
            for g in args.graphs:
                try:
                    c = truncation_case(n, g, args.random_policies, args.train_iterations)
                except (ValueError, MemoryError) as e:
                    skipped.append(f"N = {n}, {g}: not computed exactly ({e})")
                    continue
                cases.append(c)
                print(f"[truncation] N={n} {g}: {sum(p['seconds'] for p in c['policies']):.0f} s", file=sys.stderr)
        data["truncation"] = {"cases": cases, "skipped": skipped}
        md += ["### (a) Truncation error of the kappa-hop gradient against Theorem 1 (exact)", "",
               truncation_markdown(cases, skipped), ""]
        if args.figure and cases:
            truncation_figure(cases, args.figure)
    if args.part in ("learning", "all"):
        runs = []
        for s in args.seeds:  # seeds outer: an interrupted run still covers every kappa
            for k in args.kappas:
                r = learning_run(args.agents, k, s, args.iterations, args.eval_episodes, args.critic_episodes)
                runs.append(r)
                print(f"[learning] kappa={k} seed={s}: {r['wall_s']:.0f} s, final J {r.get('final_J')}",
                      file=sys.stderr)
                if args.json:  # after every run: an interrupted study keeps what it measured
                    with open(args.json, "w") as f:
                        json.dump({**data, "learning": runs}, f, indent=1)
        data["learning"] = runs
        md += ["### (b) Learning against kappa", "", learning_markdown(runs, args.agents)]
    md.append(f"(total {(time.perf_counter() - start) / 60:.1f} min)")
    print("\n".join(md))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(data, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
