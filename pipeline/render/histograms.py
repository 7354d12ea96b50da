"""The distributions: normalised image residuals and deviations, each with its expected curve."""

from __future__ import annotations

import numpy as np
import pandas as pd

from .plotting import WIDTH, chart, plotter, save


def histograms(path, residuals: pd.DataFrame, dev: pd.DataFrame):
    """Normalised residuals with the expected (Rayleigh) curve; deviations with the normal curve of their sigma.

    Parameters
    ----------
    path : where the PNG goes
    residuals : DataFrame, one row per observation: ``w`` (sqrt of the test statistic over sigma0), ``outlier``
    dev : DataFrame, one row per target: ``deviation_mm``, ``sigma_deviation_mm`` (mm), ``excluded``

    Returns
    -------
    img : (h, w, 3) uint8 ndarray; range : dict
    """
    p = plotter(shape=(1, 2), size=(WIDTH, 560))
    w = residuals.loc[~residuals["outlier"], "w"].to_numpy(float)
    w = w[np.isfinite(w)]
    edges = np.linspace(0, max(4.5, np.ceil(w.max() * 2) / 2), 37)
    counts, _ = np.histogram(w, edges)
    mid = 0.5 * (edges[1:] + edges[:-1])
    width = edges[1] - edges[0]
    ch = chart(p, 0, 0, "normalised image residuals (accepted observations)", "w = sqrt(T) / sigma0 (per image point)",
               "observations")
    ch.bar(mid, counts, color="steelblue")
    t = np.linspace(0, edges[-1], 200)
    ch.line(t, len(w) * width * t * np.exp(-t * t / 2), color="red", width=2)  # chi with 2 dof (Rayleigh)
    d = dev.loc[~dev["excluded"], "deviation_mm"].to_numpy()
    sig = float(np.sqrt(np.mean(dev.loc[~dev["excluded"], "sigma_deviation_mm"] ** 2)))
    lim = max(np.abs(d).max(), 3 * sig)
    e2 = np.linspace(-lim, lim, 41)
    c2, _ = np.histogram(d, e2)
    m2 = 0.5 * (e2[1:] + e2[:-1])
    ch2 = chart(p, 0, 1, "deviations from the best fit", "deviation (mm, outward positive)", "targets")
    ch2.bar(m2, c2, color="darkorange")
    tt = np.linspace(-lim, lim, 200)
    ch2.line(tt, len(d) * (e2[1] - e2[0]) * np.exp(-0.5 * (tt / sig) ** 2) / (sig * np.sqrt(2 * np.pi)),
             color="black", width=2)
    img = save(p, path)
    return img, {"w": [float(w.min()), float(w.max())], "deviation_mm": [float(d.min()), float(d.max())]}
