"""`momarl plot`: the paper's Fig. 1(b,c) from run directories, runs overlaid.

  J.png          one subplot per objective: the per-iteration estimate of J^m(theta_t) (metrics.jsonl
                 j_mean) with a shaded +/- 1.96 SE band (j_se), one line per run; when several runs share
                 an algorithm, their mean over runs (on the iterations all of them have) as a thick line.
  grad_norm.png  ||g_t||_2 over t (g_norm), log y axis, the same overlay.

Runs of one algorithm share a colour family (shades), so seeds stay distinguishable.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agent_node.config import UserError, make_folder
from agent_node.rundir import RunDir

REQUIRED_KEYS = ("t", "j_mean", "j_se", "g_norm")
_FAMILIES = ("Blues", "Oranges", "Greens", "Reds", "Purples", "Greys")


@dataclass
class PlotConfig:
    run_dirs: list[Path]
    """Run directories (each with metrics.jsonl; config.json for the legend)."""
    out: Path | None = None
    """Output folder; default the first run directory."""


@dataclass
class RunMetrics:
    run_dir: Path
    algorithm: str
    seed: int | str
    t: np.ndarray  # (T,) int
    j_mean: np.ndarray  # (T, M)
    j_se: np.ndarray  # (T, M)
    g_norm: np.ndarray  # (T,)

    @property
    def label(self) -> str:
        return f"{self.algorithm} s{self.seed}"


def _run_identity(run_dir: Path) -> tuple[str, int | str]:
    cfg_path = RunDir(run_dir).config
    try:
        cfg = json.loads(cfg_path.read_text())
        return str(cfg.get("algorithm", "?")), cfg.get("seed", "?")
    except (OSError, ValueError, AttributeError):
        return run_dir.name, "?"


def load_metrics(run_dir: Path) -> RunMetrics:
    """Parse a run directory's metrics.jsonl; UserError (one line) if it is missing, empty or malformed.

    A malformed *last* line is skipped (a run killed mid-write); a malformed line elsewhere is an error.
    """
    run_dir = Path(run_dir)
    if not run_dir.exists():
        raise UserError(f"no such run directory: {run_dir}")
    if not run_dir.is_dir():
        raise UserError(f"{run_dir} is not a directory (pass run directories, not files)")
    path = RunDir(run_dir).metrics
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise UserError(f"{run_dir} has no {path.name} (not a run directory?)") from None
    except OSError as e:
        raise UserError(f"cannot read {path}: {e.strerror}") from None
    lines = [(k + 1, ln) for k, ln in enumerate(text.splitlines()) if ln.strip()]
    records = []
    for pos, (lineno, line) in enumerate(lines):
        try:
            rec = json.loads(line)
            if not isinstance(rec, dict):
                raise ValueError("not an object")
            missing = [k for k in REQUIRED_KEYS if k not in rec]
            if missing:
                raise UserError(f"{path}:{lineno}: missing key(s) {', '.join(missing)}")
            records.append((int(rec["t"]), [float(x) for x in rec["j_mean"]], [float(x) for x in rec["j_se"]],
                            float(rec["g_norm"])))
        except UserError:
            raise
        except (ValueError, TypeError):
            if pos == len(lines) - 1 and records:
                break  # truncated last line of an interrupted run
            raise UserError(f"{path}:{lineno}: not a valid metrics record") from None
    if not records:
        raise UserError(f"{path} is empty (the run has not finished an iteration yet)")
    n_obj = {len(r[1]) for r in records} | {len(r[2]) for r in records}
    if len(n_obj) != 1 or 0 in n_obj:
        raise UserError(f"{path}: j_mean / j_se do not have one consistent number of objectives")
    records.sort(key=lambda r: r[0])
    algorithm, seed = _run_identity(run_dir)
    return RunMetrics(
        run_dir=run_dir,
        algorithm=algorithm,
        seed=seed,
        t=np.array([r[0] for r in records], dtype=np.int64),
        j_mean=np.array([r[1] for r in records], dtype=np.float64),
        j_se=np.array([r[2] for r in records], dtype=np.float64),
        g_norm=np.array([r[3] for r in records], dtype=np.float64),
    )


def _group_by_algorithm(runs: list[RunMetrics]) -> dict[str, list[RunMetrics]]:
    groups: dict[str, list[RunMetrics]] = {}
    for r in runs:
        groups.setdefault(r.algorithm, []).append(r)
    return groups


def _colours(groups: dict[str, list[RunMetrics]]):
    """-> ({id(run): colour}, {algorithm: dark colour}) with one colour family per algorithm."""
    from matplotlib import colormaps

    run_colour, mean_colour = {}, {}
    for g, (alg, members) in enumerate(groups.items()):
        cmap = colormaps[_FAMILIES[g % len(_FAMILIES)]]
        k = len(members)
        shades = np.linspace(0.45, 0.8, k) if k > 1 else [0.65]
        for r, s in zip(members, shades, strict=True):
            run_colour[id(r)] = cmap(float(s))
        mean_colour[alg] = cmap(0.98)
    return run_colour, mean_colour


def _common_mean(members: list[RunMetrics], values) -> tuple[np.ndarray, np.ndarray]:
    """Mean over runs of values(run) (indexed like run.t) on the iterations every run has."""
    common = members[0].t
    for r in members[1:]:
        common = np.intersect1d(common, r.t)
    stacked = [values(r)[np.searchsorted(r.t, common)] for r in members]
    return common, np.mean(stacked, axis=0)


def plot_runs(runs: list[RunMetrics], out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = _group_by_algorithm(runs)
    run_colour, mean_colour = _colours(groups)
    n_obj = max(r.j_mean.shape[1] for r in runs)
    written = []

    fig, axes = plt.subplots(1, n_obj, figsize=(4.6 * n_obj, 3.8), squeeze=False, sharex=True)
    for m, ax in enumerate(axes[0]):
        for r in runs:
            if m >= r.j_mean.shape[1]:
                continue
            c = run_colour[id(r)]
            j, se = r.j_mean[:, m], r.j_se[:, m]
            ax.fill_between(r.t, j - 1.96 * se, j + 1.96 * se, color=c, alpha=0.18, linewidth=0)
            ax.plot(r.t, j, color=c, linewidth=1.1, label=r.label)
        for alg, members in groups.items():
            members = [r for r in members if m < r.j_mean.shape[1]]
            if len(members) > 1:
                t, mean = _common_mean(members, lambda r, m=m: r.j_mean[:, m])
                ax.plot(t, mean, color=mean_colour[alg], linewidth=2.4,
                        label=f"{alg} mean ({len(members)} runs)")
        ax.set_title(rf"$J^{{{m + 1}}}(\theta_t)$ (objective {m + 1})")
        ax.set_xlabel("iteration $t$")
        ax.grid(True, alpha=0.3)
    axes[0][0].set_ylabel(r"$J^m(\theta_t)$ estimate $\pm$ 1.96 SE")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 6), fontsize="small", frameon=False)
    fig.tight_layout(rect=(0, 0.06 + 0.04 * ((len(labels) - 1) // 6), 1, 1))
    path = out / "J.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    written.append(path)

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    any_positive = False
    for r in runs:
        g = np.where(r.g_norm > 0, r.g_norm, np.nan)
        any_positive |= bool(np.any(np.isfinite(g)))
        ax.plot(r.t, g, color=run_colour[id(r)], linewidth=1.1, label=r.label)
    for alg, members in groups.items():
        if len(members) > 1:
            t, mean = _common_mean(members, lambda r: r.g_norm)
            ax.plot(t, np.where(mean > 0, mean, np.nan), color=mean_colour[alg], linewidth=2.4,
                    label=f"{alg} mean ({len(members)} runs)")
    if any_positive:
        ax.set_yscale("log")
    ax.set_xlabel("iteration $t$")
    ax.set_ylabel(r"$\|g_t\|_2$")
    ax.set_title(r"norm of the policy-gradient direction $\|g_t\|_2$")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize="small")
    fig.tight_layout()
    path = out / "grad_norm.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    written.append(path)
    return written


def main(cfg: PlotConfig) -> int:
    if not cfg.run_dirs:
        raise UserError("pass at least one run directory")
    runs = [load_metrics(Path(d)) for d in cfg.run_dirs]
    out = Path(cfg.out) if cfg.out is not None else Path(cfg.run_dirs[0])
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} exists and is not a directory")
    make_folder(out, "output folder")
    for path in plot_runs(runs, out):
        print(path)
    return 0
