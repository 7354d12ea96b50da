"""Stage 6, report: the PDF inspection report (Jinja2 HTML from ``templates/``, printed by WeasyPrint),
and beside it the per-target table and the gridded deviation field as CSV.

Reads the outputs of every earlier stage (JSON and Parquet) and the render stage's figures; writes
``<build>/report.pdf``, ``<build>/targets.csv`` and ``<build>/deviation_grid.csv``, each through a
temporary file renamed into place.
"""

from __future__ import annotations

import datetime as dt
import importlib.metadata
import json
import logging
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from .. import __version__
from ..errors import PipelineError
from ..io.tables import read_json

log = logging.getLogger("pipeline.report")

STAGE = "report"
TEMPLATES = Path(__file__).resolve().parents[2] / "templates"
PACKAGES = ("numpy", "scipy", "pandas", "pyarrow", "pyvista", "vtk", "jinja2", "weasyprint")
REJECTED_LISTED = 40  # rejected observations listed with their test values


def read_inputs(build_dir: Path) -> dict:
    build = Path(build_dir)
    need = build / "render" / "figures.json"
    if not need.is_file():
        raise PipelineError("the render stage has not run (make render)", file=need)
    from .render import read_results

    return read_results(build) | {"figures": read_json(need)["figures"],
                                  "stats": read_json(build / "render" / "stats.json"),
                                  "render_dir": (build / "render").resolve()}


def targets_table(inputs: dict) -> pd.DataFrame:
    """The per-target table of the appendix and of targets.csv."""
    dev = inputs["deviations"]
    pts = inputs["points"].set_index("point").loc[dev["point"]]
    return pd.DataFrame({
        "point": dev["point"].to_numpy(), "X_m": pts["X"].to_numpy(), "Y_m": pts["Y"].to_numpy(),
        "Z_m": pts["Z"].to_numpy(),
        "sigma_X_mm": np.sqrt(pts["cov_XX"].to_numpy()) * 1e3, "sigma_Y_mm": np.sqrt(pts["cov_YY"].to_numpy()) * 1e3,
        "sigma_Z_mm": np.sqrt(pts["cov_ZZ"].to_numpy()) * 1e3, "n_rays": pts["n_rays"].to_numpy(),
        "azimuth_deg": dev["azimuth_deg"].to_numpy(), "height_m": dev["height_m"].to_numpy(),
        "height_above_base_m": dev["height_above_base_m"].to_numpy(),
        "deviation_mm": dev["deviation_mm"].to_numpy(), "sigma_deviation_mm": dev["sigma_deviation_mm"].to_numpy(),
        "radial_deviation_mm": dev["radial_deviation_mm"].to_numpy(),
        "design_deviation_mm": dev["design_deviation_mm"].astype(float).to_numpy(),
        "excluded_from_fit": dev["excluded"].to_numpy(), "beyond_tolerance": dev["exceeds_tolerance"].to_numpy(),
    })


def _versions() -> dict:
    out = {"tower-inspect": __version__}
    for name in PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def _config_lines(cfg: dict) -> list[tuple[str, str]]:
    """The configuration as ``table.key = value`` pairs (keys left at no value are left out)."""
    out = []
    for table, values in cfg.items():
        items = values.items() if table != "camera" else (
            (f"{cam}.{k}", v) for cam, keys in values.items() for k, v in keys.items())
        for key, value in items:
            if value is None or value == {} or value == "":
                continue
            out.append((f"{table}.{key}", json.dumps(value, default=str)))
    return out


def context(inputs: dict) -> dict:
    """Everything the template prints."""
    cfg = inputs["config"]
    cal = inputs["calibrate"]
    res = inputs["residuals"]
    rejected = res[res["outlier"] & (res["rejected_in_round"] > 0)].sort_values("w", ascending=False)
    not_intersected = int((res["outlier"] & (res["rejected_in_round"] == 0)).sum())
    cams = cfg["camera"]
    targets = targets_table(inputs)
    figures = {f["file"].rsplit(".", 1)[0]: f for f in inputs["figures"]}
    provenance = cal.get("provenance", {})
    return {
        "project": cfg["project"], "cameras": cams, "config": cfg, "calibration": cal, "shape": inputs["shape"],
        "stats": inputs["stats"], "import_summary": inputs["import_summary"], "figures": figures,
        "figure_list": inputs["figures"], "render_dir": inputs["render_dir"].as_uri(),
        "rejected": rejected.head(REJECTED_LISTED).to_dict("records"), "rejected_total": int(len(rejected)),
        "not_intersected": not_intersected, "targets": targets.to_dict("records"),
        "stations": inputs["stations"].to_dict("records"),
        "processed": dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "versions": _versions(), "inputs": provenance.get("inputs", {}),
        "config_lines": _config_lines(cfg),
        "correlation": np.array(cal["correlation"]), "shape_correlation": np.array(inputs["shape"]["correlation"]),
    }


def render_html(ctx: dict) -> str:
    import jinja2

    env = jinja2.Environment(loader=jinja2.FileSystemLoader(str(TEMPLATES)), autoescape=jinja2.select_autoescape(),
                             undefined=jinja2.StrictUndefined, trim_blocks=True, lstrip_blocks=True)
    env.filters["f"] = lambda v, fmt="%.1f": "–" if v is None or (isinstance(v, float) and not np.isfinite(v)) \
        else fmt % v
    env.filters["e"] = lambda v, digits=3: "–" if v is None else f"{v:.{digits}e}"
    return env.get_template("report.html.j2").render(**ctx)


def write_pdf(html: str, path: Path):
    """Print the HTML to ``path`` through a temporary file renamed into place."""
    import weasyprint

    for noisy in ("fontTools", "weasyprint"):  # font subsetting logs every table at INFO
        logging.getLogger(noisy).setLevel(logging.WARNING)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".report-", suffix=".pdf", dir=path.parent)
    os.close(fd)
    try:
        weasyprint.HTML(string=html, base_url=str(TEMPLATES)).write_pdf(tmp)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def _write_csv(frame: pd.DataFrame, path: Path, **kwargs):
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}-", suffix=".csv", dir=path.parent)
    os.close(fd)
    try:
        frame.to_csv(tmp, **kwargs)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def main(project_dir: Path, build_dir: Path) -> dict:
    start = time.perf_counter()
    inputs = read_inputs(build_dir)
    ctx = context(inputs)
    html = render_html(ctx)
    build = Path(build_dir)
    _write_csv(targets_table(inputs), build / "targets.csv", index=False, float_format="%.4f")
    tmp = build / ".deviation_grid.csv.tmp"
    shutil.copyfile(inputs["render_dir"] / "deviation_grid.csv", tmp)
    os.replace(tmp, build / "deviation_grid.csv")
    write_pdf(html, build / "report.pdf")  # the Make target, last
    log.info("report: %s (%d figures, %d targets) in %.1f s", build / "report.pdf", len(inputs["figures"]),
             len(ctx["targets"]), time.perf_counter() - start)
    return ctx
