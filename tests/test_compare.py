"""The compare stage on simulated epoch pairs of one tower with known truth: each later survey has its own
camera set-up and noise (its own seed) and a known added deformation.  The movement is found where it
exceeds what the survey can detect, nothing is found where the shell stayed, the displacements' sigmas
agree with their actual errors, and the outputs have the contract's names.

Each pair costs two blocks (the changed and the unchanged pair of a seed share their earlier epoch, one
block); the error statistics pool several pairs, because one pair's
errors are dominated by a few shape modes of each block (the largest carries about 30 % of the point
variance: docs/compare.md), so a single pair's RMS error over RMS sigma scatters by some 15 %."""

from __future__ import annotations

import dataclasses
import json
import logging

import numpy as np
import pandas as pd
import pytest

from pipeline import simulate
from pipeline.__main__ import main as cli

CONTRACT_COLUMNS = ["point", "dX_mm", "dY_mm", "dZ_mm", "displacement_normal_mm", "sigma_displacement_normal_mm",
                    "test_statistic", "significant", "mdd_mm", "azimuth_deg", "height_m"]
BASE = dataclasses.replace(simulate.cet_iasi_spec(), n_missing=0)
ALPHA = 0.001  # [monitoring] alpha, the default
SEEDS = (1, 2, 3, 4)  # the later epochs' seeds; each pair's earlier epoch has seed + 100
EPOCHS = []  # every (project folder, build folder) the pairs built: their blocks are judged against truth too


def grown(deformation: simulate.Deformation) -> simulate.Deformation:
    """The known change, a few centimetres over a few metres: the first bulge (6 m wide) grows by 80 mm,
    a new dent of 60 mm (4 m wide)."""
    b = deformation.bulges[0]
    return dataclasses.replace(deformation, bulges=(dataclasses.replace(b, amplitude_mm=b.amplitude_mm + 80.0),)
                               + deformation.bulges[1:] + (simulate.Bulge(250.0, 45.0, -60.0, 4.0),))


def quarter_moved(deformation: simulate.Deformation) -> simulate.Deformation:
    """A quarter of the shell (azimuth 90 to 180 degrees) moved outward by 50 mm as a whole."""
    return dataclasses.replace(deformation, sectors=(simulate.Sector(90.0, 180.0, 50.0),))


DESIGN = {"shape": "hyperboloid", **{k: getattr(BASE.tower, k) for k in (
    "throat_radius", "c", "throat_height", "bottom_height", "top_height", "wall_thickness")}}


def _run(stages, project, build):
    """The stages in this process, their log quiet."""
    logging.getLogger("pipeline").setLevel(logging.ERROR)
    try:
        for stage in stages:
            assert cli([stage, str(project), "--build", str(build)]) == 0
    finally:
        logging.getLogger("pipeline").setLevel(logging.NOTSET)


def earlier_epoch(root, seed: int):
    """The earlier epoch of the pairs of later ``seed`` (its own seed + 100, the shell as simulated) through
    import .. fit, in ``root`` (project folder ``early<seed>``, its build beside the pairs' in ``root/build``).
    The changed and the unchanged pair of a seed share it: built once per folder (an epoch of EPOCHS once)."""
    early = root / f"early{seed}"
    if not (root / "build" / early.name / "fit").is_dir():
        simulate.write_project(simulate.simulate(dataclasses.replace(BASE, seed=seed + 100)), early,
                               {"name": "t", "epoch": "1979-06-14"}, {"design": DESIGN})
        _run(("import", "triangulate", "calibrate", "fit"), early, root / "build" / early.name)
        EPOCHS.append((early, root / "build" / early.name))
    return early


def build_pair(root, name: str, seed: int, change=None) -> tuple[pd.DataFrame, dict, np.ndarray]:
    """Two simulated epochs in ``root``: the earlier (:func:`earlier_epoch`) and the later ``name`` (``seed``,
    ``change`` applied to the deformation) through import .. calibrate, fit and compare; the displacements table,
    the summary and the true normal displacements (mm, rows of the table)."""
    early = earlier_epoch(root, seed)
    later = dataclasses.replace(BASE, seed=seed, deformation=change(BASE.deformation) if change else BASE.deformation)
    late = root / name
    simulate.write_project(simulate.simulate(later), late, {"name": "t", "epoch": "1985-06-14"},
                           {"design": DESIGN, "monitoring": {"previous": f"../{early.name}"}})
    _run(("import", "triangulate", "calibrate", "fit", "compare"), late, root / "build" / name)
    EPOCHS.append((late, root / "build" / name))
    out = root / "build" / name / "compare"
    table = pd.read_parquet(out / "displacements.parquet")
    truths = [pd.read_csv(e / "truth" / "points.csv").set_index("point") for e in (early, late)]
    true = (truths[1]["normal_displacement_mm"] - truths[0]["normal_displacement_mm"]).reindex(table["point"])
    return table, json.loads((out / "summary.json").read_text()), true.to_numpy()


@pytest.fixture(scope="module")
def pairs_root(tmp_path_factory):
    """The folder of every pair's epochs (the earlier ones shared: :func:`earlier_epoch`)."""
    return tmp_path_factory.mktemp("pairs")


@pytest.fixture(scope="module")
def changed(pairs_root):
    return [build_pair(pairs_root, f"grown{seed}", seed, grown) for seed in SEEDS]


@pytest.fixture(scope="module")
def unchanged(pairs_root):
    return [build_pair(pairs_root, f"same{seed}", seed) for seed in SEEDS]


@pytest.fixture(scope="module")
def sector(pairs_root):
    return build_pair(pairs_root, "sector", 7, quarter_moved)


def test_outputs_follow_the_contract(changed):
    table, summary, _ = changed[0]
    assert list(table.columns[:len(CONTRACT_COLUMNS)]) == CONTRACT_COLUMNS
    for key in ("epoch", "previous_epoch", "years", "n_compared", "n_significant", "datum_points", "global_test"):
        assert key in summary
    assert set(summary["global_test"]) >= {"statistic", "critical_value", "alpha", "congruent"}
    assert summary["n_compared"] == len(table) >= 930 and abs(summary["years"] - 6.0) < 0.01
    assert summary["n_significant"] == int(table["significant"].sum())
    assert summary["covariances"].startswith("shape")


def test_moved_targets_are_found_and_unmoved_ones_are_not(changed):
    """At most 2 % of the targets that did not move are flagged; at least 90 % of those that moved by
    more than four times their displacement sigma are (pooled over the pairs)."""
    still = moved = still_flagged = moved_found = 0
    for table, _, true in changed:
        significant = table["significant"].to_numpy()
        sigma = table["sigma_displacement_normal_mm"].to_numpy()
        stayed, far = np.abs(true) < 1.0, np.abs(true) > 4 * sigma
        still, moved = still + stayed.sum(), moved + far.sum()
        still_flagged += significant[stayed].sum()
        moved_found += significant[far].sum()
    assert moved >= 12 and still >= 3000
    assert still_flagged <= 0.02 * still, (still_flagged, still)
    assert moved_found >= 0.9 * moved, (moved_found, moved)


def test_displacement_sigmas_match_the_actual_errors(changed):
    """RMS of (displacement - truth) over RMS of its sigma within [0.8, 1.25], pooled over the pairs."""
    err2, var = [], []
    for table, _, true in changed:
        err2.append((table["displacement_normal_mm"].to_numpy() - true) ** 2)
        var.append(table["sigma_displacement_normal_mm"].to_numpy() ** 2)
    ratio = np.sqrt(np.mean(np.concatenate(err2)) / np.mean(np.concatenate(var)))
    assert 0.8 <= ratio <= 1.25, ratio


def test_no_change_passes_the_global_test(unchanged):
    """Pairs of the same shell: the global test is congruent at alpha (the chance that one of four
    fails is 0.4 %), and nothing is significant beyond what alpha0 allows."""
    for table, summary, _ in unchanged:
        g = summary["global_test"]
        assert g["congruent"] and g["statistic"] < g["critical_value"], g
        assert table["significant"].sum() == 0  # a target is called moved only after the global test finds a change
    # the statistics scatter around one as F(h, f) says, not around 0.7 as with the datum left in
    stats = np.array([s["global_test"]["statistic"] for _, s, _ in unchanged])
    assert 0.85 < stats.mean() < 1.15, stats


def test_point_sigmas_match_their_errors_for_every_ray_count(changed, unchanged, sector):
    """The calibrated targets' errors over their stated sigmas, pooled over the 14 epochs the pairs built (free
    networks: the truth moved onto each block by the rigid motion that realises its inner constraints, no scale):
    RMS of err / sigma within [0.85, 1.15] for targets seen by 2, 3, 4, 5 and 6 or more photographs.  One epoch's
    ratios scatter by class (its errors are one draw of its scale and its modes, which fall unevenly on the
    classes: cet-iasi's own 1.01 / 0.87 / 0.90 / 0.93 / 0.78); pooled they do not.  And the block's scale errors
    spread as its stated scale sigma says: RMS of the errors over RMS of the sigmas within [0.7, 1.4] (14 draws:
    a standard error of 19 % on that ratio)."""
    from conftest import similarity
    from pipeline.io.tables import point_covariance_matrices

    q = {k: [] for k in ("2", "3", "4", "5", "6+")}
    scale_error, scale_sigma = [], []
    for project, build in EPOCHS:
        points = pd.read_parquet(build / "calibrate" / "points.parquet").set_index("point")
        truth = pd.read_csv(project / "truth" / "points.csv").set_index("point").loc[points.index]
        X, T = points[["X", "Y", "Z"]].to_numpy(), truth[["X", "Y", "Z"]].to_numpy()
        _, R, t = similarity(T, X, with_scale=False)
        e = X - (T @ R.T + t)
        C = point_covariance_matrices(points.reset_index())
        z2 = np.einsum("ni,nij,nj->n", e, np.linalg.inv(C), e) / 3
        rays = points["n_rays"].to_numpy()
        for k in q:
            q[k].append(z2[rays >= 6] if k == "6+" else z2[rays == int(k)])
        s, _, _ = similarity(T, X, with_scale=True)
        scale_error.append(s - 1.0)
        summary = json.loads((build / "calibrate" / "summary.json").read_text())
        scale_sigma.append(summary["datum_covariance"]["scale_sigma_ppm"] * 1e-6)
    assert len(EPOCHS) == len(set(EPOCHS)) == 14
    for k, values in q.items():
        ratio = np.sqrt(np.mean(np.concatenate(values)))
        assert 0.85 <= ratio <= 1.15, (k, ratio)
    ratio = np.sqrt(np.mean(np.square(scale_error)) / np.mean(np.square(scale_sigma)))
    assert 0.7 <= ratio <= 1.4, (ratio, scale_error, scale_sigma)


def test_a_moved_quarter_does_not_drag_the_rest(sector):
    """A quarter of the shell moved outward by 50 mm as a whole (about two sigma per target in the full
    3x3 covariances): the global test finds the change and the unmoved targets stay within their sigmas
    of zero (no share of the 50 mm passed to them through the datum).

    What this pair does not show: the quarter found.  Here the comparison puts its median movement at
    13 mm; the epochs' shape modes, fitted to a datum that still holds part of the quarter, take up the
    rest (docs/compare.md, "A part of the shell moving as a whole")."""
    table, summary, true = sector
    z = table["displacement_normal_mm"].to_numpy() / table["sigma_displacement_normal_mm"].to_numpy()
    stayed = np.abs(true) < 1.0
    assert stayed.sum() > 600 and not summary["global_test"]["congruent"]
    assert np.sqrt(np.mean(z[stayed] ** 2)) < 1.25
    assert abs(np.mean(z[stayed])) < 0.25
    assert table["significant"].to_numpy()[stayed].sum() <= 0.02 * stayed.sum()
    assert np.mean(table["displacement_normal_mm"].to_numpy()[~stayed]) > 0.0


def test_a_small_block_keeps_most_of_its_shape_beside_the_modes(tmp_path, monkeypatch):
    """Asked for more modes than a block has room for, at most a quarter of its shape's dimensions are
    given (a small block's 60 modes would leave nothing per target), and what is left per target is still
    a covariance."""
    from pipeline.core.block import adjustment as block, datum
    from conftest import imported
    from pipeline.stages import calibrate, triangulate

    solutions = []
    monkeypatch.setattr(block, "datum_shape_modes", lambda sol, k: solutions.append(sol) or datum.shape_modes(sol, k))
    spec = dataclasses.replace(simulate.SurveySpec(), n_meridians=18, n_rings=10, seed=3,
                               camera=simulate.digital_24mm(), apriori_sigma=0.5)
    simulate.write_project(simulate.simulate(spec), tmp_path / "p", {"name": "t", "epoch": "2026-01-01"})
    tables = imported(tmp_path / "p")
    calibrate.run(tables, triangulate.run(tables, tables["settings"]), tables["settings"])
    sol = solutions[-1]
    n = sol.topo.n_points
    V = datum.shape_modes(sol, k=1000)
    assert V.shape == (n, 3, (3 * n - 7) // 4)
    D = sol.shape_cov - np.einsum("nik,njk->nij", V, V)
    assert np.linalg.eigvalsh(D).min() > 0


def test_the_datum_check_warns_of_a_broad_movement_a_small_or_a_clustered_datum():
    """Without change the check warns in at most a few of 50 noise draws (8 sectors at 3 sigma: about 2 %); half
    the shell moved +60 mm inside the datum, a datum of a third of the targets, or one on half the azimuths are each
    one warning."""
    from pipeline.core.epochs.datum_check import datum_check

    rng = np.random.default_rng(5)
    az = rng.uniform(0, 360, 900)
    sigma = np.full(900, 10.0)
    everyone = np.ones(900, bool)
    false_alarms = sum(bool(datum_check(everyone, az, rng.normal(0, 10, 900), sigma)["warnings"]) for _ in range(50))
    assert false_alarms <= 5
    moved = datum_check(everyone, az, rng.normal(0, 10, 900) + 60.0 * (az < 180), sigma)
    assert any("broad movement" in w for w in moved["warnings"])
    third = datum_check(rng.uniform(size=900) < 0.33, az, rng.normal(0, 10, 900), sigma)
    assert any("too small" in w for w in third["warnings"])
    half = datum_check(az < 180, az, rng.normal(0, 10, 900), sigma)
    assert any("clustered" in w for w in half["warnings"]) and half["largest_gap_deg"] > 170
