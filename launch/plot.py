"""`momarl plot`: the paper's Fig. 1(b,c) from run directories, runs overlaid.

  J.png          one subplot per objective: the per-iteration estimate of J^m(theta_t) (metrics.jsonl
                 j_mean) with a shaded +/- 1.96 SE band (j_se), one line per run; when several runs form
                 a group, their mean over runs (on the iterations all of them have) as a thick line.
  grad_norm.png  ||g_t||_2 over t (g_norm), log y axis, the same overlay.

Runs are grouped and labelled by what differs between their configs (config.json, and `engine` /
`round_schedule` from a launched run's run_config.json), the seed aside: `train` and `train --drop 0.3` of one
seed are two groups, "faults.links.drop=0" and "faults.links.drop=0.3". `--group-by FIELD` (a dotted config
field, e.g. algorithm or params.kappa) groups by that field instead; `--label TEXT` (once per run directory)
names each run, and runs with one label form one group. A group shares a colour family (shades), so seeds stay
distinguishable.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from momarl.agent_node.runtime.config import UserError, make_folder
from momarl.agent_node.runtime.rundir import JsonlError, RunDir, read_jsonl

REQUIRED_KEYS = ("t", "j_mean", "j_se", "g_norm")
_FAMILIES = ("Blues", "Oranges", "Greens", "Reds", "Purples", "Greys")


@dataclass
class PlotConfig:
    run_dirs: list[Path]
    """Run directories (each with metrics.jsonl; config.json for the legend)."""
    out: Path | None = None
    """Output folder; default the first run directory."""
    labels: list[str] | None = None
    """One label per run directory (runs with one label form a group); default: what differs between configs."""
    group_by: str | None = None
    """A dotted config field to group runs by (e.g. algorithm, faults.links.drop); default: every differing field."""


@dataclass
class RunMetrics:
    run_dir: Path
    algorithm: str
    seed: int | str
    t: np.ndarray  # (T,) int
    j_mean: np.ndarray  # (T, M)
    j_se: np.ndarray  # (T, M)
    g_norm: np.ndarray  # (T,)
    fields: dict = dataclasses.field(default_factory=dict)  # run_fields(run_dir)
    group: str = ""  # assign_groups sets both; by default the algorithm
    label: str = ""

    def __post_init__(self):
        self.group = self.group or self.algorithm
        self.label = self.label or f"{self.group} s{self.seed}"


# What never tells two runs' settings apart (the seed is shown on its own).
IDENTITY_FIELDS = ("seed", "out", "run_name", "progress")


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict) and v:
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = json.dumps(v, sort_keys=True) if isinstance(v, dict | list) else v
    return out


def run_fields(run_dir: Path) -> dict:
    """A run's settings as dotted fields: config.json flattened, plus engine (train or launch) and, launched,
    round_schedule (run_config.json's network deadlines). {} when config.json is unreadable."""
    files = RunDir(run_dir)
    try:
        cfg = json.loads(files.config.read_text())
    except (OSError, ValueError):
        return {}
    if not isinstance(cfg, dict):
        return {}
    fields = _flatten(cfg)
    fields["engine"] = "train"
    try:
        net = json.loads(files.run_config.read_text()).get("network", {})
        fields["engine"] = "launch"
        fields["round_schedule"] = net.get("deadlines", {}).get("round_schedule")
    except (OSError, ValueError, AttributeError):
        pass
    return fields


def differing_fields(all_fields: list[dict]) -> list[str]:
    """The fields whose values are not the same in every run (identity fields aside; faults.seed aside where each
    run's follows its seed, the default)."""
    keys = sorted(set().union(*all_fields)) if all_fields else []
    follows = all(f.get("faults.seed") == f.get("seed") for f in all_fields)
    skip = set(IDENTITY_FIELDS) | ({"faults.seed"} if follows else set())
    return [k for k in keys if k not in skip and len({json.dumps(f.get(k), default=str) for f in all_fields}) > 1]


def _value(v) -> str:
    return "-" if v is None else f"{v:g}" if isinstance(v, float) else str(v)


def assign_groups(runs: list[RunMetrics], labels: list[str] | None = None, group_by: str | None = None) -> None:
    """Set each run's group and label (see the module docstring)."""
    if labels is not None:
        if len(labels) != len(runs):
            raise UserError(f"--label given {len(labels)} times for {len(runs)} run directories (give one per run)")
        for r, lab in zip(runs, labels, strict=True):
            r.group, r.label = lab, f"{lab} s{r.seed}"
        return
    if group_by is not None:
        known = set().union(*(r.fields for r in runs))
        if group_by not in known:
            close = sorted(k for k in known if group_by.split(".")[-1] in k)[:5]
            hint = f" (did you mean {', '.join(close)}?)" if close else " (a dotted config field, e.g. params.kappa)"
            raise UserError(f"--group-by {group_by}: no run has this field{hint}")
        keys = [group_by]
    else:
        keys = differing_fields([r.fields for r in runs])
    for r in runs:
        if keys:
            r.group = ", ".join(f"{k}={_value(r.fields.get(k))}" for k in keys)
        else:
            r.group = r.algorithm
        r.label = f"{r.group} s{r.seed}"


def load_metrics(run_dir: Path) -> RunMetrics:
    """Parse a run directory's metrics.jsonl; UserError (one line) if it is missing, empty or malformed.

    A torn last line (a run killed mid-write, no newline yet) is skipped; any other malformed line is an error
    (agent_node.runtime.rundir.read_jsonl).
    """
    run_dir = Path(run_dir)
    if not run_dir.exists():
        raise UserError(f"no such run directory: {run_dir}")
    if not run_dir.is_dir():
        raise UserError(f"{run_dir} is not a directory (pass run directories, not files)")
    path = RunDir(run_dir).metrics
    if not path.exists():
        raise UserError(f"{run_dir} has no {path.name} (not a run directory?)")
    try:
        lines = read_jsonl(path)
    except JsonlError as e:
        raise UserError(f"{path}:{e.lineno}: not a valid metrics record") from None
    except OSError as e:
        raise UserError(f"cannot read {path}: {e.strerror}") from None
    records = []
    for lineno, rec in enumerate(lines, 1):
        missing = [k for k in REQUIRED_KEYS if k not in rec]
        if missing:
            raise UserError(f"{path}:{lineno}: missing key(s) {', '.join(missing)}")
        try:
            records.append((int(rec["t"]), [float(x) for x in rec["j_mean"]], [float(x) for x in rec["j_se"]],
                            float(rec["g_norm"])))
        except (ValueError, TypeError):
            raise UserError(f"{path}:{lineno}: not a valid metrics record") from None
    if not records:
        raise UserError(f"{path} is empty (the run has not finished an iteration yet)")
    n_obj = {len(r[1]) for r in records} | {len(r[2]) for r in records}
    if len(n_obj) != 1 or 0 in n_obj:
        raise UserError(f"{path}: j_mean / j_se do not have one consistent number of objectives")
    records.sort(key=lambda r: r[0])
    fields = run_fields(run_dir)
    return RunMetrics(
        run_dir=run_dir,
        algorithm=str(fields.get("algorithm", run_dir.name)),
        seed=fields.get("seed", "?"),
        fields=fields,
        t=np.array([r[0] for r in records], dtype=np.int64),
        j_mean=np.array([r[1] for r in records], dtype=np.float64),
        j_se=np.array([r[2] for r in records], dtype=np.float64),
        g_norm=np.array([r[3] for r in records], dtype=np.float64),
    )


def _groups(runs: list[RunMetrics]) -> dict[str, list[RunMetrics]]:
    groups: dict[str, list[RunMetrics]] = {}
    for r in runs:
        groups.setdefault(r.group, []).append(r)
    return groups


def _colours(groups: dict[str, list[RunMetrics]]):
    """-> ({id(run): colour}, {group: dark colour}) with one colour family per group."""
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

    groups = _groups(runs)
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
    assign_groups(runs, cfg.labels, cfg.group_by)
    out = Path(cfg.out) if cfg.out is not None else Path(cfg.run_dirs[0])
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} exists and is not a directory")
    make_folder(out, "output folder")
    for path in plot_runs(runs, out):
        print(path)
    return 0
