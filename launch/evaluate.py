"""`momarl evaluate`: J^m of a saved policy by Monte Carlo, and exactly on the joint MDP for small N.

The input is a policy .npz (see launch/run.py save_policy and ../shared/spec/path_network.md, "Saved
policy format") or a run directory holding one. The environment is rebuilt from the npz's config_json
when present (any registered environment, agent_node.runtime.envs), otherwise it is the default path network (ring)
with N = theta.shape[0].

Monte Carlo: env_server.rollout.monte_carlo_returns (mean and standard error per objective).
Exact (--exact, N <= EXACT_MAX_AGENTS): coordinator_free.exact gives J^m, grad J^m and the
Pareto-stationarity measure min_{lambda in simplex} ||sum_m lambda_m grad J^m||^2 (Definition 2).
"""

from __future__ import annotations

import json
import math
import sys
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydantic import ValidationError

from momarl.agent_node.runtime.config import RunConfig, UserError, format_validation_error
from momarl.agent_node.runtime.envs import EnvConfig, PathNetworkConfig
from momarl.agent_node.runtime.rundir import RunDir
from momarl.coordinator_free.exact import JointMDP, evaluate, pareto_stationarity
from momarl.env_server.factory import build_env
from momarl.env_server.rollout import monte_carlo_returns

EXACT_MAX_AGENTS = 4


@dataclass
class EvaluateConfig:
    path: Path
    """A policy .npz or a run directory (its policy.npz is used)."""
    episodes: int = 2000
    """Monte Carlo episodes."""
    exact: bool = False
    """Also exact J^m and the Pareto-stationarity measure (N <= EXACT_MAX_AGENTS)."""
    json: bool = False
    """Print one JSON object instead of a table."""
    seed: int = 0
    """Seed of the Monte Carlo rollouts."""


@dataclass
class LoadedPolicy:
    path: Path
    theta: np.ndarray  # (N, |S_i|, |A_i|) float64, finite (the sizes are checked against the env it is run on)
    config: RunConfig | None  # from config_json, if the file has one
    meta: dict = field(default_factory=dict)  # algorithm, seed, iterations, graph, kappa, t_hat (if present)

    @property
    def n_agents(self) -> int:
        return int(self.theta.shape[0])


def resolve_policy_path(path: Path) -> Path:
    path = Path(path)
    if path.is_dir():
        p = RunDir(path).policy
        if not p.is_file():
            raise UserError(f"{path} is a directory without {p.name} (not a finished run directory?)")
        return p
    if not path.exists():
        raise UserError(f"no such file or directory: {path}")
    if not path.is_file():
        raise UserError(f"{path} is not a regular file")
    return path


def _scalar(value: np.ndarray):
    v = value.item() if value.ndim == 0 else value.tolist()
    return v.decode() if isinstance(v, bytes) else v


def load_policy(path: Path) -> LoadedPolicy:
    """Read and validate a policy .npz (or a run directory's). Raises UserError with a one-line message."""
    p = resolve_policy_path(path)
    try:
        archive = np.load(p, allow_pickle=False)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
        raise UserError(f"{p} is not a readable .npz file ({type(e).__name__})") from None
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise UserError(f"{p} is a single .npy array, not an .npz archive with a 'theta' entry")
    with archive:
        if "theta" not in archive.files:
            raise UserError(f"{p} has no 'theta' array (entries: {', '.join(archive.files) or 'none'})")
        try:
            raw = archive["theta"]
            extras = {k: archive[k] for k in archive.files if k != "theta"}
        except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
            msg = f"{p}: cannot read its arrays ({type(e).__name__}: {e})"
            raise UserError(msg.splitlines()[0]) from None
    if not (np.issubdtype(raw.dtype, np.floating) or np.issubdtype(raw.dtype, np.integer)):
        raise UserError(f"{p}: theta must be a real numeric array, got dtype {raw.dtype}")
    if raw.ndim != 3 or min(raw.shape) < 1:
        raise UserError(f"{p}: theta must have shape (N, |S_i|, |A_i|), got {raw.shape}")
    theta = raw.astype(np.float64)
    if not np.all(np.isfinite(theta)):
        bad = int((~np.isfinite(theta)).sum())
        raise UserError(f"{p}: theta has {bad} non-finite value(s) (NaN or inf)")

    meta: dict = {}
    for key in ("algorithm", "seed", "iterations", "graph", "kappa", "t_hat", "format_version"):
        if key in extras:
            try:
                meta[key] = _scalar(extras[key])
            except ValueError:
                pass
    config = None
    if "config_json" in extras:
        text = _scalar(extras["config_json"])
        if not isinstance(text, str):
            raise UserError(f"{p}: config_json must be a string")
        try:
            config = RunConfig.model_validate_json(text)
        except ValidationError as e:
            raise UserError(f"{p}: invalid config_json: {format_validation_error(e)}") from None
        if config.env.n_agents != theta.shape[0]:
            raise UserError(f"{p}: theta has N = {theta.shape[0]} agents but its config_json says "
                            f"n_agents = {config.env.n_agents}")
    return LoadedPolicy(path=p, theta=theta, config=config, meta=meta)


def env_config_of(policy: LoadedPolicy) -> EnvConfig:
    if policy.config is not None:
        return policy.config.env
    return PathNetworkConfig(n_agents=policy.n_agents)


def monte_carlo(env, theta: np.ndarray, episodes: int, seed: int) -> dict:
    res = monte_carlo_returns(env, theta, episodes=episodes, horizon=None, seed=seed)
    out: dict = {"episodes": episodes, "seed": seed}
    for k, v in res.items():
        if k in ("returns", "mean", "stderr", "se"):
            continue
        if isinstance(v, np.ndarray):
            v = v.tolist()
        elif isinstance(v, np.generic):
            v = v.item()
        out[k] = v
    out["J"] = [float(x) for x in np.asarray(res["mean"], dtype=np.float64).reshape(-1)]
    se = res["stderr"] if "stderr" in res else res["se"]
    out["se"] = [float(x) for x in np.asarray(se, dtype=np.float64).reshape(-1)]
    return out


def exact_evaluation(env, theta: np.ndarray) -> dict:
    n = theta.shape[0]
    if n > EXACT_MAX_AGENTS:
        raise UserError(f"--exact needs N <= {EXACT_MAX_AGENTS} agents (the joint state space grows like "
                        f"{env.n_local_states}^N); this policy has N = {n}")
    try:
        mdp = JointMDP(env)
    except ValueError as e:
        raise UserError(f"exact evaluation impossible: {e}") from None
    ev = evaluate(mdp, theta)
    value, lam = pareto_stationarity(ev.grad)
    grad_norms = np.sqrt((ev.grad.reshape(ev.grad.shape[0], -1) ** 2).sum(axis=1))
    return {
        "J": [float(x) for x in ev.J],
        "grad_norm": [float(x) for x in grad_norms],
        "pareto_stationarity": float(value),
        "lambda": [float(x) for x in np.asarray(lam).reshape(-1)],
        "joint_states": int(mdp.n_states),
    }


def evaluate_policy(cfg: EvaluateConfig) -> dict:
    """The whole evaluation as a JSON-ready dict (raises UserError / UserError on bad input)."""
    if cfg.episodes < 1:
        raise UserError(f"--episodes must be >= 1, got {cfg.episodes}")
    if cfg.seed < 0:
        raise UserError(f"--seed must be >= 0, got {cfg.seed}")
    policy = load_policy(cfg.path)
    if cfg.exact and policy.n_agents > EXACT_MAX_AGENTS:  # fail before the (long) Monte Carlo part
        raise UserError(f"--exact needs N <= {EXACT_MAX_AGENTS} agents (the joint state space grows like "
                        f"|S_i|^N); this policy has N = {policy.n_agents}")
    env_cfg = env_config_of(policy)
    env = build_env(env_cfg)
    if policy.theta.shape[1:] != (env.n_local_states, env.n_local_actions):
        raise UserError(f"{policy.path}: theta must have shape (N, {env.n_local_states}, {env.n_local_actions}) for "
                        f"its environment {env_cfg.name}, got {policy.theta.shape}")
    result: dict = {
        "policy": str(policy.path),
        "n_agents": policy.n_agents,
        "env": {"source": "config_json" if policy.config is not None else "default",
                **json.loads(env_cfg.model_dump_json())},
        "meta": policy.meta,
        "monte_carlo": monte_carlo(env, policy.theta, cfg.episodes, cfg.seed),
        "exact": exact_evaluation(env, policy.theta) if cfg.exact else None,
    }
    return result


def _fmt(x: float) -> str:
    return f"{x:.4f}" if math.isfinite(x) else str(x)


def format_table(result: dict) -> str:
    meta = result["meta"]
    env = result["env"]
    desc = [f"N = {result['n_agents']}", f"graph {env['graph']}"]
    if "algorithm" in meta:
        desc.insert(0, str(meta["algorithm"]))
    if "seed" in meta:
        desc.append(f"seed {meta['seed']}")
    if "iterations" in meta:
        desc.append(f"T = {meta['iterations']}")
    if env["source"] == "default":
        desc.append("no config_json: default path network")
    lines = [f"policy {result['policy']} ({', '.join(desc)})"]
    mc, ex = result["monte_carlo"], result["exact"]
    header = ["objective", "J (Monte Carlo)", "SE", "95% CI"]
    if ex is not None:
        header += ["J (exact)", "||grad J||"]
    rows = []
    for m, (j, se) in enumerate(zip(mc["J"], mc["se"], strict=True)):
        row = [f"J{m + 1}", _fmt(j), _fmt(se), f"[{_fmt(j - 1.96 * se)}, {_fmt(j + 1.96 * se)}]"]
        if ex is not None:
            row += [_fmt(ex["J"][m]), f"{ex['grad_norm'][m]:.3e}"]
        rows.append(row)
    widths = [max(len(r[c]) for r in [header, *rows]) for c in range(len(header))]
    for r in [header, *rows]:
        lines.append("  ".join(s.ljust(w) if c == 0 else s.rjust(w) for c, (s, w) in enumerate(zip(r, widths,
                                                                                                  strict=True))))
    extra = f", horizon {mc['horizon']}" if "horizon" in mc else ""
    lines.append(f"Monte Carlo: {mc['episodes']} episodes{extra}, seed {mc['seed']}")
    if ex is not None:
        lam = ", ".join(f"{x:.3f}" for x in ex["lambda"])
        lines.append(f"Pareto stationarity: min_lambda ||sum_m lambda_m grad J^m||^2 = "
                     f"{ex['pareto_stationarity']:.4e} at lambda = ({lam})")
        lines.append(f"exact evaluation over {ex['joint_states']} reachable joint states")
    return "\n".join(lines)


def main(cfg: EvaluateConfig) -> int:
    result = evaluate_policy(cfg)
    if cfg.json:
        sys.stdout.write(json.dumps(result) + "\n")
    else:
        print(format_table(result))
    return 0
