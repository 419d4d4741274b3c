"""The summary of a ``torchmsk convert -m`` sweep: ``multirun.csv``, ``summary.md`` and a plot.

Hydra runs each job of a sweep in its own process (joblib) and directory; at the end of the sweep
:class:`SweepSummary` (a Hydra ``Callback``, registered in ``configs/convert.yaml``'s
``hydra.callbacks``) reads every job directory — its overrides from ``.hydra/hydra.yaml``, its
results from ``report.json``, or its failure from ``error.txt`` — and writes into the sweep
directory:

- ``multirun.csv``: one row per job: ``job``, ``overrides``, one column per overridden key,
  ``status`` (``ok`` | ``failed``), ``error``, the feasibility numbers (``J_initial``, ``J_final``,
  ``tau_ext_rms``, ``balance_rms``, ``zmp_inside_fraction``, ``wall_s``) and every number of the
  report's ``effect_metrics`` and ``naturalness``, flattened to dotted column names
  (``effect_metrics.injury.knee_angle_r_range_deg.effect``);
- ``summary.md``: the same as a Markdown table;
- ``summary_<key>.png`` when exactly one of the varying overrides has numbers for values: every
  result column that varies across the finished jobs against that value (one line per
  combination of the other varying overrides).

If any job failed, the sweep ends with exit status 1 after writing the summary.
"""
from __future__ import annotations

import csv
import io
import json
import math
import sys
import traceback
from pathlib import Path
from typing import Any

import yaml

try:  # the callback base class; the functions below work without Hydra
    from hydra.experimental.callback import Callback
except ImportError:  # pragma: no cover
    Callback = object

__all__ = ["SweepSummary", "summarize_sweep", "write_job_error", "ERROR_FILE", "FEASIBILITY"]

ERROR_FILE = "error.txt"
FEASIBILITY = ("J_initial", "J_final", "tau_ext_rms", "balance_rms", "zmp_inside_fraction", "wall_s")
_FLATTENED = ("effect_metrics", "naturalness")
_MAX_PANELS = 12


def write_job_error(job_dir, error: BaseException) -> Path:
    """Write ``error`` (its message, then the traceback being handled) to ``JOB_DIR/error.txt``."""
    path = Path(job_dir) / ERROR_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    text = f"{type(error).__name__}: {error}\n\n" + "".join(
        traceback.format_exception(type(error), error, error.__traceback__))
    path.write_text(text, encoding="utf-8")
    return path


def _flatten(value: Any, prefix: str, out: dict) -> None:
    """Numbers (and strings) of nested dicts as ``prefix.key.key`` entries; lists are left out."""
    if isinstance(value, dict):
        for k, v in value.items():
            _flatten(v, f"{prefix}.{k}", out)
    elif isinstance(value, bool) or value is None or isinstance(value, (int, float, str)):
        out[prefix] = value


def _override_value(override: str) -> tuple[str, str]:
    key, _, value = override.partition("=")
    return key.lstrip("+~"), value


def _job_rows(sweep_dir: Path) -> list[dict]:
    rows = []
    for hydra_yaml in sweep_dir.rglob("hydra.yaml"):
        job_dir = hydra_yaml.parent.parent
        hydra = (yaml.safe_load(hydra_yaml.read_text(encoding="utf-8")) or {}).get("hydra", {})
        overrides = list(hydra.get("overrides", {}).get("task") or [])
        row: dict[str, Any] = {"job": hydra.get("job", {}).get("num"), "overrides": " ".join(overrides),
                               "dir": str(job_dir.relative_to(sweep_dir))}
        row.update(dict(_override_value(o) for o in overrides))
        report, error = job_dir / "report.json", job_dir / ERROR_FILE
        if error.is_file():
            row.update(status="failed", error=error.read_text(encoding="utf-8").split("\n", 1)[0])
        elif not report.is_file():
            row.update(status="failed", error="no report.json and no error.txt (interrupted or killed?)")
        else:
            r = json.loads(report.read_text(encoding="utf-8"))
            row.update(status="ok", error="")
            row.update({k: r[k] for k in FEASIBILITY if k in r})
            for key in _FLATTENED:
                if isinstance(r.get(key), dict):
                    _flatten(r[key], key, row)
        rows.append(row)
    rows.sort(key=lambda r: (r["job"] is None, r["job"] if r["job"] is not None else 0, r["dir"]))
    return rows


def _columns(rows: list[dict]) -> tuple[list[str], list[str]]:
    """(override keys, result columns) in a stable order."""
    keys: list[str] = []
    results: list[str] = []
    fixed = {"job", "overrides", "dir", "status", "error", *FEASIBILITY}
    for r in rows:
        for o in r["overrides"].split():
            k = _override_value(o)[0]
            if k not in keys:
                keys.append(k)
    for r in rows:
        for k in r:
            if k not in fixed and k not in keys and k not in results:
                results.append(k)
    present = [k for k in FEASIBILITY if any(k in r for r in rows)]
    return keys, present + results


def _number(value) -> float | None:
    if isinstance(value, bool):
        return None
    try:
        x = float(value)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def _cell(value) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value).replace("|", "\\|")


def _swept_numeric_key(rows: list[dict], keys: list[str]) -> tuple[str | None, list[str]]:
    """(the one varying override key whose values are all numbers, the other varying keys)."""
    varying = [k for k in keys if len({r.get(k) for r in rows}) > 1]
    numeric = [k for k in varying if all(_number(r.get(k)) is not None for r in rows)]
    if len(numeric) != 1:
        return None, []
    return numeric[0], [k for k in varying if k != numeric[0]]


def _plot(path: Path, rows: list[dict], key: str, groups: list[str], columns: list[str]) -> Path | None:
    """Every result column that varies across the finished jobs against ``key``: one line per
    combination of the other varying overrides ``groups``."""
    ok = [r for r in rows if r["status"] == "ok"]
    panels = [c for c in columns if c != "wall_s"
              and all(_number(r.get(c)) is not None for r in ok) and len({_number(r.get(c)) for r in ok}) > 1]
    if len(ok) < 2 or not panels:
        return None
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    panels = panels[:_MAX_PANELS]
    lines: dict[tuple, list[dict]] = {}
    for r in sorted(ok, key=lambda r: _number(r[key])):
        lines.setdefault(tuple(r.get(g) for g in groups), []).append(r)
    n = len(panels)
    ncol = min(3, n)
    nrow = math.ceil(n / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 3.0 * nrow), squeeze=False)
    for ax, c in zip(axes.flat, panels):
        for label, rs in lines.items():
            ax.plot([_number(r[key]) for r in rs], [_number(r[c]) for r in rs], "o-",
                    label=" ".join(f"{g}={v}" for g, v in zip(groups, label)) or None)
        ax.set_xlabel(key)
        ax.set_title(c, fontsize=8)
        ax.grid(alpha=0.3)
        if groups:
            ax.legend(fontsize=6)
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def summarize_sweep(sweep_dir) -> dict:
    """Write ``multirun.csv``, ``summary.md`` (and the plot) for the jobs under ``sweep_dir``.

    Returns ``{"rows": [...], "failed": n, "csv": path, "markdown": path, "plot": path | None}``."""
    sweep_dir = Path(sweep_dir)
    rows = _job_rows(sweep_dir)
    keys, results = _columns(rows)
    header = ["job", "overrides", *keys, "status", "error", *results, "dir"]
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=header, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    csv_path = sweep_dir / "multirun.csv"
    csv_path.write_text(buf.getvalue(), encoding="utf-8")

    swept, groups = _swept_numeric_key(rows, keys)
    plot = _plot(sweep_dir / f"summary_{swept}.png", rows, swept, groups, results) if swept else None
    failed = sum(r["status"] != "ok" for r in rows)
    md = [f"# Sweep {sweep_dir}", "",
          f"{len(rows)} jobs, {len(rows) - failed} finished, {failed} failed. All columns: `multirun.csv`.", ""]
    if plot:
        md += [f"![results against {swept}]({plot.name})", ""]
    cols = ["job", *keys, "status", *results]
    md.append("| " + " | ".join(c.removeprefix("effect_metrics.") for c in cols) + " |")
    md.append("|" + "---|" * len(cols))
    for r in rows:
        md.append("| " + " | ".join(_cell(r.get(c)) for c in cols) + " |")
    errors = [r for r in rows if r["status"] != "ok"]
    if errors:
        md += ["", "## Failed jobs", ""] + [f"- job {r['job']} (`{r['dir']}`): {r['error']}" for r in errors]
    md_path = sweep_dir / "summary.md"
    md_path.write_text("\n".join(md) + "\n", encoding="utf-8")
    return {"rows": rows, "failed": failed, "csv": csv_path, "markdown": md_path, "plot": plot}


class SweepSummary(Callback):
    """Hydra callback: at the end of a multirun, :func:`summarize_sweep` on its sweep directory;
    exit status 1 if any job failed."""

    def on_multirun_end(self, config, **kwargs) -> None:
        sweep_dir = Path(str(config.hydra.sweep.dir))
        if not sweep_dir.is_dir():
            return
        s = summarize_sweep(sweep_dir)
        print(f"sweep: {len(s['rows'])} jobs, {s['failed']} failed; summary in {s['markdown']}", flush=True)
        if s["failed"]:
            print(f"torchmsk convert: {s['failed']} of {len(s['rows'])} jobs failed (see {s['markdown']})",
                  file=sys.stderr)
            raise SystemExit(1)
