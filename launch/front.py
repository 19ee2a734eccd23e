"""`momarl front [train flags] --runs K [--workers W] [--out DIR] [--run-name NAME]`: a measured Pareto front.

K trainings (`launch.run.train`, in-process engine) run in W worker processes with one progress bar over all
their iterations. Run k (k = 0..K-1) gets seed = seed + k and, with `--steer preference` (the default), its own
preference vector lambda_init (see below). Every final policy (policy.npz theta) is evaluated:
exactly on the joint MDP for N <= 4 (coordinator_free.exact via launch.evaluate.exact_evaluation), otherwise by
Monte Carlo with `--front-episodes` episodes and one common seed for all policies (common random numbers), with
standard errors. The results go to DIR/NAME (DIR = --out, NAME = --run-name or front-<setting>-K<K>-s<seed>):

  front.json   reference_point (and reference_point_rule), hypervolume, points (the non-dominated policies,
               each {"J", "J_se" (Monte Carlo only), "policy": path relative to front.json, "seed",
               "theta_init_std", "lambda_init"}), dominated (the others), expected_utility (mean over the
               simplex-lattice weights w of max_p w . J_p) and expected_utility_weights, evaluation, steering,
               config
  front.png    the pairwise 2-D projections J^a vs J^b with the front highlighted, and a 3-D view
  events.out.tfevents.*  eval/hypervolume (step = number of finished runs, in finishing order) and the front's
               settings as the text "hyperparameters" (as a run's config.json in its run directory)
  runs/run<k>-s<seed>/   each training's run directory (config.json, metrics.jsonl, policy.npz, ...)

Reference point: each objective's "stay forever" value (launch.pareto.stay_forever_value), computed from the
env of the run configuration; `--reference-point a,b,c` replaces it.

Steering: the algorithm picks its own trade-off (lambda by the min-norm rule (15)), from lambda_{i,0} =
params.lambda_init (uniform by default). `--steer preference` gives run k a preference vector lambda_init = w_k,
the points of the simplex lattice with `--preference-divisions` D divisions (K of them spread evenly over the
lattice, or all in turn when K is larger; with
eta_lambda,t = 1/(t+1)^2 about half of lambda_{i,0} stays in lambda_t, so each run is pulled toward its w_k).
`--steer init-spread` instead varies the initial policy theta_{i,1} ~ N(0, theta_init_std^2): run k gets the
spread theta_init_std * (init_std_max / theta_init_std)^(k / (K-1)) (geometric from the configured value up to
--init-std-max); `--steer seeds` varies the seed only. Every mode also gives run k the seed seed + k.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import dataclasses
import json
import math
import multiprocessing as mp
import os
import queue
import signal
import sys
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from momarl.agent_node.runtime.config import RunConfig, UserError
from momarl.agent_node.runtime.envs import n_objectives, stay_action
from momarl.agent_node.runtime.rundir import RunDir, atomic_write_json
from momarl.env_server.factory import build_env

from .evaluate import exact_evaluation, monte_carlo
from .flags import add_train_flags, check_eval_episodes, load_run_config
from .pareto import (
    ReferencePointError,
    expected_utility,
    hypervolume,
    nondominated_mask,
    simplex_lattice,
    stay_forever_value,
)
from .run import train
from .tblog import HPARAMS_TAG, TensorBoardLog, hparams_markdown

FRONT_JSON = "front.json"
FRONT_PNG = "front.png"
RUNS_SUBDIR = "runs"
EXACT_MAX_AGENTS = 4
STEER_MODES = ("preference", "init-spread", "seeds")
REFERENCE_RULE = ("stay_forever: J^m of the policy that never moves, (1/N) sum_i r_i^m(s_0, stay) / (1 - gamma^m); "
                  "a run that collapses to standing still scores 0")


@dataclass
class FrontConfig:
    base: RunConfig
    """The training configuration shared by every run (train flags); out / run_name name the front's folder."""
    runs: int = 8
    """K: number of trainings."""
    workers: int | None = None
    """W: worker processes (default min(K, CPU count))."""
    steer: Literal["preference", "init-spread", "seeds"] = "preference"
    """preference: seed + k and lambda_init = the k-th simplex-lattice point; init-spread: seed + k and a geometric
    spread of theta_init_std; seeds: seed + k only."""
    preference_divisions: int = 4
    """--steer preference: the lattice of preference vectors with entries j / D (D = this)."""
    init_std_max: float = 3.0
    """The largest theta_init_std of --steer init-spread (run K-1)."""
    eval_episodes: int = 500
    """Monte Carlo episodes of each run's summary.json."""
    front_episodes: int = 2000
    """Monte Carlo episodes per policy for the front when N > 4."""
    front_seed: int = 12345
    """Seed of those rollouts (common to every policy)."""
    eu_divisions: int = 10
    """Expected utility weights: all w on the simplex with entries k / eu_divisions."""
    reference_point: tuple[float, ...] | None = None
    """Hypervolume reference point; default each objective's stay-forever value."""

    def front_name(self) -> str:
        if self.base.run_name:
            return self.base.run_name
        b, e, p = self.base, self.base.env, self.base.params
        return f"front-{b.algorithm}-N{e.n_agents}-{e.graph}-k{p.kappa}-T{p.iterations}-K{self.runs}-s{b.seed}"

    def front_dir(self) -> Path:
        return self.base.out / self.front_name()

    def run_std(self, k: int) -> float:
        std0 = self.base.params.theta_init_std
        if self.steer != "init-spread" or self.runs == 1:
            return std0
        if std0 <= 0:
            return self.init_std_max * k / (self.runs - 1)
        return float(std0 * (self.init_std_max / std0) ** (k / (self.runs - 1)))

    def run_preference(self, k: int) -> tuple[float, ...] | None:
        if self.steer != "preference":
            return self.base.params.lambda_init
        lattice = simplex_lattice(n_objectives(self.base.env), self.preference_divisions)
        if self.runs <= len(lattice):  # K points spread evenly over the lattice's order, else every point in turn
            k = round(k * (len(lattice) - 1) / max(self.runs - 1, 1))
        return tuple(float(x) for x in lattice[k % len(lattice)])

    def run_configs(self) -> list[RunConfig]:
        out = []
        for k in range(self.runs):
            seed = self.base.seed + k
            params = dataclasses.replace(self.base.params, theta_init_std=self.run_std(k),
                                         lambda_init=self.run_preference(k))
            out.append(self.base.model_copy(update={
                "seed": seed, "params": params, "out": self.front_dir() / RUNS_SUBDIR,
                "run_name": f"run{k:02d}-s{seed}", "progress": False}))
        return out


# ------------------------------------------------------------------------------------------------ flags

def add_flags(parser: argparse.ArgumentParser) -> None:
    """The train flags plus the front's own."""
    add_train_flags(parser)
    g = parser.add_argument_group("front")
    g.add_argument("--runs", type=int, default=8, metavar="K", help="number of trainings (default 8)")
    g.add_argument("--workers", type=int, default=None, metavar="W",
                   help="worker processes (default min(K, CPU count))")
    g.add_argument("--steer", choices=STEER_MODES, default="preference",
                   help="preference: seed + k and a preference vector lambda_init per run (simplex lattice); "
                        "init-spread: seed + k and theta_init_std spread geometrically up to --init-std-max; "
                        "seeds: seed + k only (default preference: the widest measured front)")
    g.add_argument("--init-std-max", type=float, default=3.0, help="largest theta_init_std of init-spread (3.0)")
    g.add_argument("--preference-divisions", type=int, default=4, metavar="D",
                   help="--steer preference: preference vectors with entries j / D, taken in turn (default 4)")
    g.add_argument("--front-episodes", type=int, default=2000,
                   help="Monte Carlo episodes per policy when N > 4 (default 2000)")
    g.add_argument("--eu-divisions", type=int, default=10,
                   help="expected utility over the simplex lattice with this many divisions (default 10)")
    g.add_argument("--reference-point", type=str, default=None, metavar="A,B,C",
                   help="hypervolume reference point (default: each objective's stay-forever value)")


def _parse_reference(text: str | None) -> tuple[float, ...] | None:
    if text is None:
        return None
    try:
        values = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise UserError(f"--reference-point must be comma-separated numbers, got {text!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise UserError(f"--reference-point must be finite, got {text!r}")
    return values


def config_from_args(args) -> FrontConfig:
    return FrontConfig(base=load_run_config(args), runs=args.runs, workers=args.workers, steer=args.steer,
                       init_std_max=args.init_std_max, preference_divisions=args.preference_divisions,
                       eval_episodes=check_eval_episodes(args),
                       front_episodes=args.front_episodes, eu_divisions=args.eu_divisions,
                       reference_point=_parse_reference(args.reference_point))


# ------------------------------------------------------------------------------------------------ checks

def validate(cfg: FrontConfig) -> None:
    if cfg.runs < 1:
        raise UserError(f"--runs must be >= 1, got {cfg.runs}")
    if cfg.workers is not None and cfg.workers < 1:
        raise UserError(f"--workers must be >= 1, got {cfg.workers}")
    if cfg.steer not in STEER_MODES:
        raise UserError(f"--steer must be one of {', '.join(STEER_MODES)}, got {cfg.steer!r}")
    if not (math.isfinite(cfg.init_std_max) and cfg.init_std_max >= 0):
        raise UserError(f"--init-std-max must be a finite number >= 0, got {cfg.init_std_max}")
    if cfg.preference_divisions < 1:
        raise UserError(f"--preference-divisions must be >= 1, got {cfg.preference_divisions}")
    if cfg.front_episodes < 2:
        raise UserError(f"--front-episodes must be >= 2 (standard errors), got {cfg.front_episodes}")
    if cfg.eu_divisions < 1:
        raise UserError(f"--eu-divisions must be >= 1, got {cfg.eu_divisions}")
    if cfg.eval_episodes < 1:
        raise UserError(f"--eval-episodes must be >= 1, got {cfg.eval_episodes}")
    m = n_objectives(cfg.base.env)
    if cfg.reference_point is not None and len(cfg.reference_point) != m:
        raise UserError(f"--reference-point needs {m} values (one per objective), got {len(cfg.reference_point)}")


def prepare_front_dir(path: Path) -> None:
    """Create the folder and prove it writable; refuse one that already holds a front."""
    if (path / FRONT_JSON).exists():
        raise UserError(f"{path} already holds a front ({FRONT_JSON}); pass another --out or --run-name")
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".write-test-"):
            pass
    except OSError as e:
        raise UserError(f"cannot write the front to {path}: {e.strerror or e}") from None
    existing = path / RUNS_SUBDIR
    if existing.exists() and any(existing.iterdir()):
        raise UserError(f"{existing} already holds runs; pass another --out or --run-name")


# ------------------------------------------------------------------------------------------------ workers

_progress_queue = None


def _init_worker(q) -> None:
    global _progress_queue
    _progress_queue = q


def evaluate_theta(env, theta: np.ndarray, episodes: int, seed: int) -> dict:
    """Exact J^m for N <= 4, else Monte Carlo mean and standard error."""
    if theta.shape[0] <= EXACT_MAX_AGENTS:
        ex = exact_evaluation(env, theta)
        return {"evaluation": "exact", "J": ex["J"], "J_se": None,
                "pareto_stationarity": ex["pareto_stationarity"]}
    mc = monte_carlo(env, theta, episodes, seed)
    return {"evaluation": "monte_carlo", "J": mc["J"], "J_se": mc["se"]}


def _train_and_evaluate(job: dict) -> dict:

    cfg = RunConfig.model_validate_json(job["config"])
    q = _progress_queue

    def tick(_rec) -> None:
        if q is not None:
            q.put(1)

    summary = train(cfg, on_iteration=tick, eval_episodes=job["eval_episodes"], log=lambda *_a, **_k: None)
    run_dir = Path(summary["run_dir"])
    with np.load(RunDir(run_dir).policy, allow_pickle=False) as z:
        theta = np.asarray(z["theta"], dtype=np.float64)
    ev = evaluate_theta(build_env(cfg.env), theta, job["front_episodes"], job["front_seed"])
    lam0 = cfg.params.lambda_init
    return {"k": job["k"], "run_dir": str(run_dir), "seed": cfg.seed,
            "theta_init_std": cfg.params.theta_init_std,
            "lambda_init": None if lam0 is None else [float(x) for x in lam0], **ev}


def run_all(cfg: FrontConfig, jobs: list[dict], on_result) -> None:
    """Run the jobs in worker processes; one tqdm bar over every iteration (if cfg.base.progress)."""
    workers = min(cfg.workers or os.cpu_count() or 1, len(jobs))
    total = len(jobs) * cfg.base.params.iterations
    bar = None
    if cfg.base.progress:
        from tqdm import tqdm

        bar = tqdm(total=total, desc=f"front ({len(jobs)} runs, {workers} workers)", unit="it", file=sys.stderr,
                   dynamic_ncols=True)
    ctx = mp.get_context("spawn")  # no inherited threads or locks of the parent (e.g. under pytest)
    q = ctx.Queue()
    done_runs = 0
    old_sigterm = None
    if threading.current_thread() is threading.main_thread():  # SIGTERM ends the workers too, as Ctrl-C does
        old_sigterm = signal.signal(signal.SIGTERM, _sigterm)
    try:
        with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker,
                                    initargs=(q,)) as pool:
            pending = {pool.submit(_train_and_evaluate, job) for job in jobs}
            try:
                while pending:
                    finished, pending = cf.wait(pending, timeout=0.25, return_when=cf.FIRST_COMPLETED)
                    _drain(q, bar)
                    for fut in finished:
                        on_result(fut.result())  # a worker's exception is raised here
                        done_runs += 1
                        if bar is not None:
                            bar.set_postfix_str(f"runs done {done_runs}/{len(jobs)}")
            except BaseException:  # a failed run, Ctrl-C: do not wait for the other runs to finish
                workers_alive = ctx.active_children()
                pool.shutdown(wait=False, cancel_futures=True)
                for proc in workers_alive:
                    proc.terminate()
                for proc in workers_alive:
                    proc.join(timeout=10)
                raise
        _drain(q, bar)
    finally:
        if old_sigterm is not None:
            signal.signal(signal.SIGTERM, old_sigterm)
        if bar is not None:
            bar.close()
        q.close()
        q.join_thread()


def _sigterm(signum, _frame):
    raise KeyboardInterrupt


def _drain(q, bar) -> None:
    n = 0
    while True:
        try:
            n += q.get_nowait()
        except queue.Empty:
            break
    if bar is not None and n:
        bar.update(n)


# ------------------------------------------------------------------------------------------------ front

def build_front(results: list[dict], reference_point, eu_divisions: int, front_dir: Path) -> dict:
    """front.json's content from the evaluated runs (ordered by k). Raises ReferencePointError."""
    results = sorted(results, key=lambda r: r["k"])
    J = np.array([r["J"] for r in results], dtype=np.float64)
    ref = np.asarray(reference_point, dtype=np.float64)
    hv = hypervolume(J, ref)
    mask = nondominated_mask(J)
    weights = simplex_lattice(J.shape[1], eu_divisions)

    def entry(r: dict) -> dict:
        e = {"J": [float(x) for x in r["J"]],
             "policy": os.path.relpath(RunDir(r["run_dir"]).policy, front_dir),
             "seed": r["seed"], "theta_init_std": r["theta_init_std"], "lambda_init": r.get("lambda_init")}
        if r.get("J_se") is not None:
            e["J_se"] = [float(x) for x in r["J_se"]]
        if r.get("pareto_stationarity") is not None:
            e["pareto_stationarity"] = r["pareto_stationarity"]
        e["inside_reference_box"] = bool(np.all(np.asarray(r["J"]) > ref))
        return e

    return {
        "reference_point": ref.tolist(),
        "hypervolume": hv,
        "points": [entry(r) for r, nd in zip(results, mask, strict=True) if nd],
        "dominated": [entry(r) for r, nd in zip(results, mask, strict=True) if not nd],
        "expected_utility": expected_utility(J, weights),
        "expected_utility_weights": {"kind": "simplex_lattice", "divisions": eu_divisions, "count": len(weights)},
        "evaluation": results[0]["evaluation"],
    }


def plot_front(front: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    P = np.array([p["J"] for p in front["points"]], dtype=np.float64)
    D = np.array([p["J"] for p in front["dominated"]], dtype=np.float64).reshape(-1, P.shape[1])
    ref = np.asarray(front["reference_point"])
    m = P.shape[1]
    everything = np.vstack([P, D])
    lo, hi = everything.min(axis=0), everything.max(axis=0)
    pad = np.maximum(0.08 * (hi - lo), 0.02)
    lo, hi = lo - pad, hi + pad  # zoom on the policies; the reference point is marked only if it falls inside
    pairs = [(a, b) for a in range(m) for b in range(a + 1, m)]
    ncols = len(pairs) + (1 if m == 3 else 0)
    fig = plt.figure(figsize=(4.2 * ncols, 4.2))
    for c, (a, b) in enumerate(pairs):
        ax = fig.add_subplot(1, ncols, c + 1)
        if len(D):
            ax.scatter(D[:, a], D[:, b], c="0.65", s=22, label="dominated")
        ax.scatter(P[:, a], P[:, b], c="tab:red", s=40, edgecolors="k", zorder=3, label="non-dominated")
        if lo[a] <= ref[a] <= hi[a] and lo[b] <= ref[b] <= hi[b]:
            ax.scatter([ref[a]], [ref[b]], marker="x", c="k", s=50, label="reference point")
        ax.set_xlim(lo[a], hi[a])
        ax.set_ylim(lo[b], hi[b])
        ax.set_xlabel(f"J{a + 1}")
        ax.set_ylabel(f"J{b + 1}")
        ax.grid(alpha=0.3)
        if c == 0:
            ax.legend(fontsize=8, loc="best")
    if m == 3:
        ax = fig.add_subplot(1, ncols, ncols, projection="3d")
        if len(D):
            ax.scatter(D[:, 0], D[:, 1], D[:, 2], c="0.65", s=18)
        ax.scatter(P[:, 0], P[:, 1], P[:, 2], c="tab:red", s=36, edgecolors="k", depthshade=False)
        for p in P:  # drop lines to the floor of the view help read depth
            ax.plot([p[0], p[0]], [p[1], p[1]], [lo[2], p[2]], c="tab:red", lw=0.6, alpha=0.5)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_zlim(lo[2], hi[2])
        ax.set_xlabel("J1")
        ax.set_ylabel("J2")
        ax.set_zlabel("J3")
    fig.suptitle(f"{len(P)} non-dominated of {len(P) + len(D)} policies; hypervolume {front['hypervolume']:.4g} "
                 f"w.r.t. {np.round(ref, 3).tolist()}, expected utility {front['expected_utility']:.4g}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _reference_point(cfg: FrontConfig) -> tuple[list[float], str]:
    if cfg.reference_point is not None:
        return [float(x) for x in cfg.reference_point], "given (--reference-point)"

    try:
        return stay_forever_value(build_env(cfg.base.env), stay_action(cfg.base.env)).tolist(), REFERENCE_RULE
    except ReferencePointError:
        raise
    except ValueError as e:
        raise UserError(f"{e}; give --reference-point") from None


def run_front(cfg: FrontConfig, log=print) -> dict:
    """Train, evaluate, write DIR/NAME/front.json + front.png + eval/hypervolume events; returns front.json."""
    validate(cfg)
    front_dir = cfg.front_dir()
    ref, rule = _reference_point(cfg)
    prepare_front_dir(front_dir)
    configs = cfg.run_configs()
    jobs = [{"k": k, "config": c.model_dump_json(), "eval_episodes": cfg.eval_episodes,
             "front_episodes": cfg.front_episodes, "front_seed": cfg.front_seed} for k, c in enumerate(configs)]
    log(f"front directory: {front_dir} ({cfg.runs} runs, steering {cfg.steer})")
    tb = TensorBoardLog(front_dir)
    tb.text(HPARAMS_TAG, hparams_markdown({
        "front": {"runs": cfg.runs, "steer": cfg.steer, "preference_divisions": cfg.preference_divisions,
                  "init_std_max": cfg.init_std_max, "front_episodes": cfg.front_episodes,
                  "front_seed": cfg.front_seed, "eu_divisions": cfg.eu_divisions, "reference_point": ref},
        **json.loads(cfg.base.model_dump_json())}))
    results: list[dict] = []

    def on_result(r: dict) -> None:
        results.append(r)
        J = np.array([x["J"] for x in results])
        if np.any(np.all(J > np.asarray(ref), axis=1)):
            tb.scalars({"eval/hypervolume": hypervolume(J, ref)}, len(results))

    try:
        run_all(cfg, jobs, on_result)
        try:
            front = build_front(results, ref, cfg.eu_divisions, front_dir)
        except ReferencePointError as e:
            raise UserError(f"{e}; runs kept in {front_dir / RUNS_SUBDIR}, no {FRONT_JSON} written") from None
    finally:
        tb.close()
    front["reference_point_rule"] = rule
    front["steering"] = {"mode": cfg.steer, "theta_init_std": [c.params.theta_init_std for c in configs],
                         "lambda_init": [c.params.lambda_init for c in configs], "seeds": [c.seed for c in configs]}
    front["runs"] = cfg.runs
    front["config"] = json.loads(cfg.base.model_dump_json())
    plot_front(front, front_dir / FRONT_PNG)
    atomic_write_json(front_dir / FRONT_JSON, front)
    return front


def main(config: FrontConfig) -> int:
    front = run_front(config)
    print(f"front: {len(front['points'])} non-dominated of {front['runs']} policies ({front['evaluation']}); "
          f"hypervolume {front['hypervolume']:.6g} w.r.t. {np.round(front['reference_point'], 4).tolist()}; "
          f"expected utility {front['expected_utility']:.6g}")
    print(f"written: {config.front_dir() / FRONT_JSON}, {config.front_dir() / FRONT_PNG}")
    return 0


def cli(argv: list[str] | None = None) -> int:
    """Standalone entry (`python -m momarl.launch.front ...`, the same flags as `momarl front`)."""
    parser = argparse.ArgumentParser(prog="momarl front", description="K trainings -> a measured Pareto front")
    add_flags(parser)
    args = parser.parse_args(argv)
    try:
        return main(config_from_args(args))
    except UserError as e:
        print(f"momarl front: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("momarl front: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(cli())
