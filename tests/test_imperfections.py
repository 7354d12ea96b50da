"""The deviation field at an FE model's nodes (make imperfections) and the deviation surface (.vtu).

A simulated shell with a known smooth deviation field: the fit's tables are written as the fit stage writes
them, the nodes are placed in the tower frame, and the export is judged against the truth and against the
interpolation's own stated error.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

import numpy as np
import pandas as pd
import pytest

from conftest import REPO
from pipeline.core.shell import field as sf
from pipeline.errors import PipelineError
from pipeline.io.tables import StageOutputs, provenance
from pipeline.stages import imperfections as imp

R_THROAT, C_AXIS = 25.0, 56.0
SIGMA_MM = 3.0  # the simulated targets' deviation noise


def true_field(az, h):
    """A smooth deviation field, mm: an ovalization, a band and a 6 m bulge at azimuth 120, height -30 m."""
    a = np.radians(az)
    arc = np.radians(((az - 120.0 + 180.0) % 360.0) - 180.0) * 40.0
    return 25.0 * np.cos(2 * a) + 8.0 * np.sin(h / 9.0) + 40.0 * np.exp(-(arc ** 2 + (h + 30.0) ** 2) / (2 * 6.0 ** 2))


def tower_frame():
    """A tilted axis and an arbitrary azimuth 0 in the object frame; the throat centre off the origin."""
    axis = np.array([0.05, -0.7, 0.71])
    axis /= np.linalg.norm(axis)
    u = np.cross(axis, [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    return np.array([3.0, -17.0, 15.0]), axis, u


def on_shell(az, h, w_mm, clockwise=True):
    """Tower-frame points at azimuth ``az`` (deg), height ``h`` (m), ``w_mm`` off the best-fit surface along its normal."""
    phi = np.radians(-az if clockwise else az)
    R = R_THROAT * np.sqrt(1 + (h / C_AXIS) ** 2)
    P = np.column_stack([R * np.cos(phi), R * np.sin(phi), h])
    return P + (np.asarray(w_mm, float) / 1e3)[:, None] * sf.outward_normal(P, R_THROAT, C_AXIS)


def simulated_fit(meridians=36, rings=26, seed=1, noise=SIGMA_MM, design=True, drop=None):
    """``deviations`` and ``shape`` as the fit stage writes them, for a grid of jittered targets."""
    rng = np.random.default_rng(seed)
    A, H = np.meshgrid(np.arange(meridians) * 360.0 / meridians, np.linspace(-68.0, 20.0, rings))
    az = np.mod(A.ravel() + rng.uniform(-1.5, 1.5, A.size), 360.0)
    h = H.ravel() + rng.uniform(-0.3, 0.3, H.size)
    if drop is not None:
        keep = ~drop(az, h)
        az, h = az[keep], h[keep]
    truth = true_field(az, h)
    d = truth + rng.normal(0.0, noise, len(az)) if noise else truth.copy()
    P = on_shell(az, h, d)
    X0, axis, u = tower_frame()
    R = sf.tower_rotation(axis, u)
    X = P @ R + X0
    az_m, h_m, _ = sf.cylindrical(P, True)
    n = len(az)
    dev = pd.DataFrame({
        "point": [f"T{i:05d}" for i in range(n)], "azimuth_deg": az_m, "height_m": h_m, "deviation_mm": d,
        "sigma_deviation_mm": np.full(n, noise or 1.0), "radial_deviation_mm": d * 1.02,
        "design_deviation_mm": pd.array(d + 10.0 if design else [None] * n, dtype="Float64"),
        "design_radial_deviation_mm": pd.array(d * 1.02 + 10.0 if design else [None] * n, dtype="Float64"),
        "excluded": np.zeros(n, bool), "exclusion_statistic": np.ones(n), "zone": np.full(n, -1),
        "exceeds_tolerance": np.zeros(n, bool), "possibly_beyond_tolerance": np.zeros(n, bool),
        "X": X[:, 0], "Y": X[:, 1], "Z": X[:, 2]})
    shape = {"X0": X0[0], "Y0": X0[1], "Z0": X0[2], "r": R_THROAT, "c": C_AXIS, "axis_direction": axis.tolist(),
             "azimuth_zero_direction": u.tolist(), "azimuth_clockwise": True, "azimuth_reference": "target T00000",
             "azimuth_sense": "clockwise seen from above"}
    return dev, shape, truth, P


def nodes_table(P, first=1):
    return pd.DataFrame({"node": np.arange(first, first + len(P)), "X": P[:, 0], "Y": P[:, 1], "Z": P[:, 2]})


def write_fit(build, dev, shape):
    folder = build / "fit"
    with StageOutputs(folder, provenance("fit", {"project.toml": "0" * 64}), last="deviations.parquet") as files:
        files.json("shape.json", shape)
        files.parquet("deviations.parquet", dev)


def test_the_written_nodes_csv_reproduces_deviations_parquet(tmp_path):
    """Through the files: the fit's tables written as the fit writes them, the targets' tower-frame coordinates
    as the nodes file (12 significant digits), nodes.csv read back equals deviations.parquet to its 1e-6 mm."""
    dev, shape, _, P = simulated_fit()
    build = tmp_path / "build"
    write_fit(build, dev, shape)
    csv = tmp_path / "targets_as_nodes.csv"
    nodes_table(P).to_csv(csv, index=False, float_format="%.12g")
    imp.main(tmp_path, build, csv)
    back = pd.read_csv(build / "imperfections" / "nodes.csv")
    parquet = pd.read_parquet(build / "fit" / "deviations.parquet")
    assert (back["status"] == "ok").all() and (back["nearest_target"] == parquet["point"]).all()
    np.testing.assert_allclose(back["normal_deviation_mm"], parquet["deviation_mm"], atol=2e-6)
    np.testing.assert_allclose(back["sigma_mm"], parquet["sigma_deviation_mm"], atol=2e-6)


def test_targets_as_nodes_reproduce_the_deviations():
    """At a target the linear interpolation is the target's value and sigma (to rounding); its azimuth and
    height come back from its tower-frame coordinates."""
    dev, shape, _, P = simulated_fit()
    dev.loc[100, "excluded"] = True  # an excluded target is not a vertex: it is interpolated from its neighbours
    dev.loc[100, "deviation_mm"] += 300.0
    out = imp.run(dev, shape, nodes_table(P))
    t = out["nodes"]
    used = ~dev["excluded"].to_numpy()
    assert (t["status"] == "ok").all()
    np.testing.assert_allclose(t["azimuth_deg"], dev["azimuth_deg"], atol=1e-9)
    np.testing.assert_allclose(t["height_m"], dev["height_m"], atol=1e-9)
    np.testing.assert_allclose(t["normal_deviation_mm"][used], dev["deviation_mm"][used], atol=1e-6)
    np.testing.assert_allclose(t["sigma_mm"][used], dev["sigma_deviation_mm"][used], atol=1e-9)
    np.testing.assert_allclose(t["design_deviation_mm"][used], dev["design_deviation_mm"].astype(float)[used], atol=1e-6)
    loo = out["summary"]["interpolation_error"]["rms_mm"]
    assert abs(t["normal_deviation_mm"][100] - true_field(dev["azimuth_deg"][100], dev["height_m"][100])) < 4 * loo
    length = np.linalg.norm(t[["dx_mm", "dy_mm", "dz_mm"]].to_numpy(), axis=1)
    np.testing.assert_allclose(length, np.abs(t["normal_deviation_mm"]), rtol=1e-12)
    # the vector is along the outward normal: its radial part has the deviation's sign
    radial = (t["dx_mm"] * t["X"] + t["dy_mm"] * t["Y"]) / np.hypot(t["X"], t["Y"])
    assert (np.sign(radial) == np.sign(t["normal_deviation_mm"])).all()


@pytest.mark.parametrize("noise", [SIGMA_MM, 0.0])
def test_between_targets_the_error_is_within_the_stated_bound(noise):
    """Nodes anywhere inside the surveyed area, 0.07 m inside the surface (a mid-surface mesh): the error against
    the true field is above what the noise alone gives and below the stated leave-one-out RMS (measured: 2.2 mm
    against 3.7 mm at 3 mm noise; 0.43 mm against 1.2 mm without noise, the linear interpolation's own error)."""
    dev, shape, _, _ = simulated_fit(noise=noise)
    rng = np.random.default_rng(7)
    az, h = rng.uniform(0, 360, 3000), rng.uniform(-66.0, 18.0, 3000)
    nodes = on_shell(az, h, np.full(len(az), -70.0))
    out = imp.run(dev, shape, nodes_table(nodes))
    t = out["nodes"]
    assert (t["status"] == "ok").all()
    np.testing.assert_allclose(t["offset_m"], -0.07, atol=1e-9)
    err = t["normal_deviation_mm"].to_numpy() - true_field(az, h)
    rms, loo = np.sqrt(np.mean(err ** 2)), out["summary"]["interpolation_error"]["rms_mm"]
    # noise alone: SIGMA sqrt(sum l_i^2), whose mean square over a triangle is SIGMA^2 / 2
    assert 0.6 * noise / np.sqrt(2) < rms < loo, (rms, loo)
    assert out["summary"]["interpolation_error"]["targets"] > 0.8 * len(dev)


def test_the_stated_sigma_bounds_the_noise_of_the_interpolated_value():
    """A flat field with noise: the interpolated value's scatter is SIGMA sqrt(sum l^2) (RMS SIGMA / sqrt 2 for
    points spread over the triangles); the stated sigma, sum |l| SIGMA = SIGMA, bounds it."""
    dev, shape, truth, _ = simulated_fit(noise=SIGMA_MM, seed=3)
    dev["deviation_mm"] -= truth  # the noise only
    rng = np.random.default_rng(11)
    az, h = rng.uniform(0, 360, 4000), rng.uniform(-66.0, 18.0, 4000)
    t = imp.run(dev, shape, nodes_table(on_shell(az, h, np.zeros(len(az)))))["nodes"]
    np.testing.assert_allclose(t["sigma_mm"], SIGMA_MM, rtol=1e-9)
    ratio = np.sqrt(np.mean(t["normal_deviation_mm"] ** 2)) / SIGMA_MM
    assert 0.6 < ratio < 0.85, ratio  # 1/sqrt(2) = 0.71 expected; ~2,000 independent triangles


def test_nodes_outside_the_surveyed_area_are_named_not_extrapolated(tmp_path):
    patch = lambda az, h: (np.abs(az - 200.0) < 25.0) & (np.abs(h + 25.0) < 12.0)  # noqa: E731
    dev, shape, _, P = simulated_fit(drop=patch)
    inside = on_shell(np.array([40.0]), np.array([-10.0]), np.zeros(1))
    above = on_shell(np.array([90.0]), np.array([24.0]), np.zeros(1))  # above the top ring
    gap = on_shell(np.array([200.0]), np.array([-25.0]), np.zeros(1))  # in the middle of the missing patch
    off = on_shell(np.array([300.0]), np.array([0.0]), np.array([2500.0]))  # 2.5 m outside the shell
    nodes = nodes_table(np.vstack([inside, above, gap, off]), first=11)
    out = imp.run(dev, shape, nodes)
    t = out["nodes"].set_index("node")
    assert list(t["status"]) == ["ok", "outside", "gap", "off_shell"]
    assert t.loc[[12, 13, 14], ["dx_mm", "normal_deviation_mm", "sigma_mm"]].isna().all().all()
    assert out["summary"]["outside"] == {"off_shell": [14], "outside": [12], "gap": [13]}
    assert out["summary"]["nodes_with_value"] == 1
    data = parse_abaqus(out["inp"])["data"]
    assert [row[0] for row in data] == [11]
    assert "outside: 12" in out["inp"] and "gap: 13" in out["inp"] and "off_shell: 14" in out["inp"]


def test_the_design_field_is_exported_with_field_design():
    dev, shape, _, P = simulated_fit()
    t = imp.run(dev, shape, nodes_table(P[:40]), field="design")["nodes"]
    np.testing.assert_allclose(t["normal_deviation_mm"], dev["deviation_mm"][:40] + 10.0, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(t[["dx_mm", "dy_mm", "dz_mm"]], axis=1), np.abs(t["normal_deviation_mm"]))
    dev, shape, _, P = simulated_fit(design=False)
    with pytest.raises(PipelineError, match="no design deviations"):
        imp.run(dev, shape, nodes_table(P[:40]), field="design")


def test_no_node_on_the_shell_is_refused():
    """Nodes in the wrong unit (mm) are all metres off the shell: one line saying what the frame must be."""
    dev, shape, _, P = simulated_fit()
    with pytest.raises(PipelineError) as err:
        imp.run(dev, shape, nodes_table(P[:50] * 1000.0))
    assert "tower frame" in str(err.value) and "\n" not in str(err.value)


def parse_abaqus(text):
    """A small reader of Abaqus input: keyword lines (``*NAME, KEY=VALUE``), comments (``**``) and data lines."""
    out = {"keywords": [], "comments": [], "data": []}
    for line in text.splitlines():
        assert len(line) <= 256, "Abaqus reads at most 256 characters a line"
        if line.startswith("**"):
            out["comments"].append(line[2:].strip())
        elif line.startswith("*"):
            name, *params = [p.strip() for p in line[1:].split(",")]
            out["keywords"].append((name.upper(), dict(p.upper().split("=", 1) for p in params)))
        elif line.strip():
            fields = [f.strip() for f in line.split(",")]
            out["data"].append((int(fields[0]), *map(float, fields[1:])))
    return out


def test_abaqus_file_reads_back_as_the_csv(tmp_path):
    dev, shape, _, P = simulated_fit()
    build = tmp_path / "build"
    write_fit(build, dev, shape)
    nodes = nodes_table(np.vstack([P[::3], on_shell(np.array([5.0]), np.array([30.0]), np.zeros(1))]), first=1001)
    csv = tmp_path / "fe nodes.csv"
    nodes.to_csv(csv, index=False, float_format="%.12g")
    imp.main(tmp_path, build, csv)
    folder = build / "imperfections"
    table = pd.read_csv(folder / "nodes.csv")
    parsed = parse_abaqus((folder / "imperfection.inp").read_text())
    assert parsed["keywords"] == [("IMPERFECTION", {"SYSTEM": "R"})]
    assert any("metres" in c for c in parsed["comments"])
    ok = table[table["status"] == "ok"]
    assert len(ok) == len(table) - 1
    data = np.array(parsed["data"])
    assert data.shape == (len(ok), 4)
    np.testing.assert_array_equal(data[:, 0].astype(int), ok["node"])
    np.testing.assert_allclose(data[:, 1:] * 1e3, ok[["dx_mm", "dy_mm", "dz_mm"]], atol=2e-6)  # both printed to 1e-6 mm
    summary = pd.read_json(folder / "summary.json", typ="series")
    assert summary["outside"]["outside"] == [int(nodes["node"].iloc[-1])]
    Rm = np.array(summary["rotation_object_to_tower"])
    np.testing.assert_allclose(Rm @ Rm.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(Rm) == pytest.approx(1.0)


@pytest.mark.parametrize("text, where", [
    ("node,X,Y,Z\n1,25,0,0\nA12,25,0,1\n", "line 3, column node: value 'A12'"),
    ("node,X,Y,Z\n1,25,0,0\n2.5,25,0,1\n", "line 3, column node: value '2.5'"),
    ("node,X,Y,Z\n1,25,0,0\n0,25,0,1\n", "line 3, column node: value '0'"),
    ("node,X,Y,Z\n1,25,0,0\n2,25,abc,1\n", "line 3, column Y: value 'abc'"),
    ("node,X,Y,Z\n7,25,0,0\n2,25,0,1\n007,25,0,2\n", "line 4, column node: value '007': node 7 appears twice"),
    ("node,X,Y\n1,25,0\n", "line 1, column Z"),
    ("node,X,Y,z\n1,25,0,0\n", "line 1, column z"),
    ("node,X,Y,Z\n", "no nodes"),
])
def test_a_bad_nodes_file_is_refused_in_one_line(tmp_path, text, where):
    path = tmp_path / "nodes.csv"
    path.write_text(text)
    with pytest.raises(PipelineError) as err:
        imp.read_nodes(path)
    message = str(err.value)
    assert message.startswith("nodes.csv") and where in message and "\n" not in message, message


def test_an_unknown_column_is_read_past_with_a_warning(tmp_path, caplog):
    path = tmp_path / "nodes.csv"
    path.write_text("node,X,Y,Z,comment\n1,25,0,0,ring 1\n+2,25,0,1,\n")
    nodes = imp.read_nodes(path)
    assert list(nodes["node"]) == [1, 2] and "comment" not in nodes
    assert "'comment' is not one the pipeline reads" in caplog.text


def test_the_command_line_names_the_bad_cell_and_exits_2(tmp_path):
    dev, shape, _, P = simulated_fit(meridians=12, rings=8)
    build = tmp_path / "build"
    write_fit(build, dev, shape)
    csv = tmp_path / "nodes.csv"
    csv.write_text("node,X,Y,Z\n1,25,0,0\n2,25,0,x1\n")
    env = {k: v for k, v in os.environ.items() if k != "DISPLAY"} | {"PYTHONPATH": str(REPO)}
    proc = subprocess.run([sys.executable, "-m", "pipeline", "imperfections", str(tmp_path), "--build", str(build),
                           "--nodes", str(csv)], capture_output=True, text=True, env=env)
    assert proc.returncode == 2
    last = proc.stderr.strip().splitlines()[-1]
    assert last == "error: nodes.csv, line 3, column Z: value 'x1': not a number", proc.stderr
    assert not (build / "imperfections").exists()  # nothing half written


def test_make_imperfections_without_nodes_fails_clearly():
    env = {k: v for k, v in os.environ.items() if not k.startswith("MAKE")}
    proc = subprocess.run(["make", "--no-print-directory", "-C", str(REPO), "imperfections"], capture_output=True,
                          text=True, env=env)
    assert proc.returncode != 0
    assert "make imperfections needs NODES=" in proc.stderr, proc.stderr


def test_the_field_at_the_grid_nodes_is_the_maps_field():
    """The node export and the maps' deviation_grid.csv interpolate on the same triangulation."""
    from pipeline.render.grid import deviation_grid

    dev, shape, _, _ = simulated_fit()
    ga, gh, G = deviation_grid(dev["azimuth_deg"].to_numpy(), dev["height_m"].to_numpy(), dev["deviation_mm"].to_numpy())
    A, H = np.meshgrid(ga[:-1], gh)
    tri = sf.periodic_triangulation(dev["azimuth_deg"].to_numpy(), dev["height_m"].to_numpy())
    got = sf.interpolate(tri, dev[["deviation_mm"]].to_numpy(), dev["sigma_deviation_mm"].to_numpy(), A.ravel(),
                         H.ravel())["values"][:, 0].reshape(A.shape)
    grid = G[:, :-1]
    assert np.array_equal(np.isfinite(got), np.isfinite(grid))
    assert np.nanmax(np.abs(got - grid)) < 1e-9


def test_the_deviation_surface_reads_back_in_pyvista(tmp_path):
    import pyvista as pv
    from pipeline.render.vtu import write_deviation_surface

    dev, shape, _, P = simulated_fit()
    dev.loc[[5, 50], "excluded"] = True
    path = tmp_path / "deviation_surface.vtu"
    info = write_deviation_surface(path, dev, shape)
    grid = pv.read(path)
    assert grid.n_points == len(dev) == info["points"]
    np.testing.assert_allclose(grid.points, P, atol=1e-9)  # the tower frame, m
    for name in ("deviation_mm", "sigma_deviation_mm", "radial_deviation_mm", "azimuth_deg", "height_m"):
        np.testing.assert_array_equal(grid.point_data[name], dev[name].to_numpy())
    np.testing.assert_array_equal(grid.point_data["design_deviation_mm"], dev["design_deviation_mm"].astype(float))
    np.testing.assert_array_equal(grid.point_data["excluded"], dev["excluded"].astype(int))
    assert list(grid.point_data["point"]) == list(dev["point"])
    triangles = grid.cells_dict[pv.CellType.TRIANGLE]
    assert not np.isin(triangles, [5, 50]).any() and len(triangles) == info["triangles"]
    np.testing.assert_array_equal(grid.cells_dict[pv.CellType.VERTEX].ravel(), [5, 50])
    # a closed band: every used target is a vertex, and no triangle spans more than a few target spacings
    assert len(np.unique(triangles)) == len(dev) - 2
    edges = np.linalg.norm(P[triangles] - P[np.roll(triangles, 1, axis=1)], axis=2)
    assert edges.max() < 20.0  # no chord across the shell (spacings 4.4 m around, 3.5 m up)
    assert len(triangles) > 1.9 * (len(dev) - 2) - 2 * 36  # a band of meridians x rings: about 2 per target


def test_100000_nodes_on_100000_targets_take_seconds():
    rng = np.random.default_rng(5)
    n = 100_000
    az, h = rng.uniform(0, 360, n), rng.uniform(-68.0, 20.0, n)
    d = true_field(az, h) + rng.normal(0, SIGMA_MM, n)
    _, shape, _, _ = simulated_fit(meridians=8, rings=4)
    dev = pd.DataFrame({"point": np.arange(n).astype(str), "azimuth_deg": az, "height_m": h, "deviation_mm": d,
                        "sigma_deviation_mm": np.full(n, SIGMA_MM), "design_deviation_mm": pd.array([None] * n, "Float64"),
                        "excluded": np.zeros(n, bool)})
    qa, qh = rng.uniform(0, 360, n), rng.uniform(-67.0, 19.0, n)
    start = time.perf_counter()
    out = imp.run(dev, shape, nodes_table(on_shell(qa, qh, np.zeros(n))))
    elapsed = time.perf_counter() - start
    assert elapsed < 30.0, elapsed  # about 3 s on the 2-core machine
    assert (out["nodes"]["status"] == "ok").mean() > 0.999
