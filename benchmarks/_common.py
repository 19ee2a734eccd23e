"""Shared helpers of the benchmark scripts: machine description, result files, doc sections, statistics.

Every script writes `benchmarks/results/<name>.json` and `<name>.md` (full runs) or the same under
`benchmarks/results/quick/` (`--quick`, git-ignored), and a full run replaces its own block of
`docs/BENCHMARKS.md` between the markers `<!-- <name>:begin -->` and `<!-- <name>:end -->`, so
every number in that file is written by the script that measured it. The benchmarks whose grid is a study
(benchmarks/_study.py: bench_faults, bench_rounds, bench_paper) print their block and leave docs/ alone.
"""

from __future__ import annotations

import json
import math
import os
import platform
import re
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

RESULTS = ROOT / "benchmarks" / "results"
DOC = ROOT / "docs" / "BENCHMARKS.md"


def results_dir(quick: bool) -> Path:
    d = RESULTS / "quick" if quick else RESULTS
    d.mkdir(parents=True, exist_ok=True)
    return d


def command_line() -> str:
    """The command that ran this script, relative to the repository root (`python -m benchmarks.<name>`)."""
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    if spec is not None and spec.name:
        return " ".join(["python", "-m", spec.name, *sys.argv[1:]])
    script = Path(sys.argv[0]).resolve()
    try:
        script = script.relative_to(ROOT)
    except ValueError:
        pass
    return " ".join(["python", str(script), *sys.argv[1:]])


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _git_commit() -> str:
    try:
        out = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, check=True)
        return out.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def machine_info() -> dict:
    import numpy as np

    try:
        import scipy

        scipy_version = scipy.__version__
    except ImportError:  # pragma: no cover
        scipy_version = "n/a"
    return {
        "nproc": os.cpu_count(),
        "cpu": _cpu_model(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy_version,
        "platform": platform.platform(),
        "load_average_at_start": [round(x, 2) for x in os.getloadavg()],
        "git_commit": _git_commit(),
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
    }


def machine_line(info: dict) -> str:
    # The CPU model, commit and date stay in the JSON results: docs say what is true, history is in git.
    return (f"Setting: {info['nproc']} cores, Python {info['python']}, numpy {info['numpy']}, scipy {info['scipy']}; "
            f"load average at start {info['load_average_at_start']} (the cores are shared with other jobs).")


def md_table(headers: list[str], rows: list[list]) -> str:
    def cell(x) -> str:
        return str(x)

    out = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    out += ["| " + " | ".join(cell(x) for x in r) + " |" for r in rows]
    return "\n".join(out)


def t_quantile_975(dof: int) -> float:
    from scipy import stats

    return float(stats.t.ppf(0.975, dof))


def mean_ci95(values) -> tuple[float, float]:
    """Mean and half-width of the 95% Student-t confidence interval of the mean (across seeds)."""
    import numpy as np

    v = np.asarray(values, dtype=np.float64)
    n = v.size
    mean = float(v.mean())
    if n < 2:
        return mean, float("nan")
    return mean, t_quantile_975(n - 1) * float(v.std(ddof=1)) / math.sqrt(n)


def welch_ci95(a, b) -> tuple[float, float, float]:
    """mean(a) - mean(b), the half-width of its 95% Welch confidence interval, and the two-sided p-value."""
    import numpy as np
    from scipy import stats

    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    va, vb = a.var(ddof=1) / a.size, b.var(ddof=1) / b.size
    diff = float(a.mean() - b.mean())
    se = math.sqrt(va + vb)
    if se == 0.0:
        return diff, 0.0, 0.0 if diff != 0 else 1.0
    dof = (va + vb) ** 2 / (va**2 / (a.size - 1) + vb**2 / (b.size - 1))
    half = float(stats.t.ppf(0.975, dof)) * se
    p = float(2 * stats.t.sf(abs(diff) / se, dof))
    return diff, half, p


def write_results(name: str, quick: bool, data: dict, markdown: str) -> tuple[Path, Path]:
    d = results_dir(quick)
    jpath, mpath = d / f"{name}.json", d / f"{name}.md"
    jpath.write_text(json.dumps(data, indent=2, default=_json_default) + "\n")
    mpath.write_text(markdown.rstrip() + "\n")
    return jpath, mpath


def _json_default(obj):
    import numpy as np

    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot encode {type(obj).__name__}")


def update_doc_block(name: str, markdown: str) -> bool:
    """Replace the block between <!-- name:begin --> and <!-- name:end --> of docs/BENCHMARKS.md.

    Returns False (and changes nothing) when the file or the markers are missing.
    """
    if not DOC.exists():
        return False
    text = DOC.read_text()
    begin, end = f"<!-- {name}:begin -->", f"<!-- {name}:end -->"
    pattern = re.compile(re.escape(begin) + r".*?" + re.escape(end), re.S)
    if not pattern.search(text):
        return False
    block = f"{begin}\n{markdown.rstrip()}\n{end}"
    DOC.write_text(pattern.sub(lambda _m: block, text, count=1))
    return True


def publish(name: str, quick: bool, data: dict, markdown: str) -> None:
    """Print the markdown, write the result files, and (full runs only) update docs/BENCHMARKS.md."""
    print(markdown)
    jpath, mpath = write_results(name, quick, data, markdown)
    print(f"\nwrote {jpath.relative_to(ROOT)} and {mpath.relative_to(ROOT)}")
    if not quick:
        if update_doc_block(name, markdown):
            print(f"updated the {name} block of {DOC.relative_to(ROOT)}")
        else:
            print(f"note: no <!-- {name}:begin/end --> block in {DOC.relative_to(ROOT)}; not updated")


def fmt(x: float, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "n/a"
    return f"{x:.{digits}f}"


def fmt_ci(mean: float, half: float, digits: int = 3) -> str:
    return f"{mean:.{digits}f} ± {half:.{digits}f}"


@contextmanager
def worktree_of(ref: str, where: Path) -> Iterator[Path]:
    """A detached git worktree of commit `ref` at `where` (the code before a change, for side-by-side runs),
    removed on exit."""
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(where), ref], check=True,
                   capture_output=True)
    try:
        yield where
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(where)], capture_output=True)
