"""Seeded simulation of a photogrammetric cooling-tower survey with known truth.

A survey is built from plain specifications (:class:`SurveySpec`): a tower
(:class:`Tower`, the design hyperboloid), a deformation field
(:class:`Deformation`: lean of the axis, ovalization, local bulges and dents),
a camera (:class:`Camera`, film in mm or digital in px, with lens distortion of
eq. 3.1), and a network of camera sites on a circle with several exposures per
site (:class:`Network`).  :func:`simulate` returns the observations a survey
team would hand in and the truth behind them; :func:`write_project` writes a
project folder (``project.toml``, CSVs) and the truth beside it (``truth/``).

The simulation frame ("site frame"): right-handed, metres, X east, Y north,
Z up, origin on the tower axis at the base (ground).  Meridian azimuths are
bearings: clockwise from north seen from above.  Targets are named
``M<meridian>R<ring>`` (``M01R01`` is on the northern meridian, lowest ring).

Measured image coordinates obey eq. 2.1 plus distortion: the correction of
eq. 3.1 added to the measured coordinate gives the projective one.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from .core.camera import distortion, geometry
from .core.shell import hyperboloid as hb
from .progress import progress


@dataclass(frozen=True)
class Tower:
    """Design shell: a hyperboloid of revolution about a vertical axis (eq. 4.1)."""

    throat_radius: float = 25.0  # m
    c: float = 56.04  # m
    throat_height: float = 78.0  # m above the base
    bottom_height: float = 8.0  # m, lower edge of the shell (top of the columns)
    top_height: float = 100.0  # m
    wall_thickness: float = 0.14  # m, mid-shell

    def radius(self, height):
        """Design radius (m) at ``height`` (m above the base)."""
        return hb.radius_at(np.asarray(height, float) - self.throat_height, self.throat_radius, self.c)

    def normal(self, azimuth_rad, height):
        """Outward unit normal (site frame) of the design surface, (n, 3)."""
        az = np.asarray(azimuth_rad, float)
        h = np.asarray(height, float)
        r = self.radius(h)
        # gradient of x^2 + y^2 - r0^2 (1 + (z - zt)^2 / c^2), halved
        g = np.column_stack([r * np.sin(az), r * np.cos(az), -self.throat_radius ** 2 * (h - self.throat_height)
                             / self.c ** 2])
        return g / np.linalg.norm(g, axis=1, keepdims=True)


@dataclass(frozen=True)
class Bulge:
    """A local imperfection: Gaussian normal displacement (outward positive)."""

    azimuth_deg: float
    height: float  # m above the base
    amplitude_mm: float  # positive: bulge outwards; negative: dent
    radius: float  # m, Gaussian standard deviation along the surface


@dataclass(frozen=True)
class Sector:
    """A uniform normal displacement (mm, outward positive) of every target between two azimuths (deg,
    clockwise from ``azimuth_from`` to ``azimuth_to``): a sector of the shell moved as a whole."""

    azimuth_from: float
    azimuth_to: float
    amplitude_mm: float


@dataclass(frozen=True)
class Deformation:
    """Known departure of the built shell from the design."""

    lean_mm_per_m: float = 0.6  # horizontal offset of the axis per metre of height
    lean_azimuth_deg: float = 130.0  # bearing towards which the axis leans
    ovalization_mm: float = 30.0  # cos 2(theta - phase) normal amplitude at the top (half at the bottom)
    ovalization_azimuth_deg: float = 20.0
    bulges: tuple = (
        Bulge(45.0, 30.0, 45.0, 6.0),
        Bulge(200.0, 60.0, -35.0, 8.0),
        Bulge(300.0, 88.0, 25.0, 5.0),
        Bulge(115.0, 16.0, -50.0, 7.0),
    )
    sectors: tuple = ()  # Sector displacements (none in the sample)

    def normal_displacement_mm(self, tower: Tower, azimuth_deg, height):
        """Displacement (mm) along the design normal, outward positive: bulges and ovalization."""
        az = np.asarray(azimuth_deg, float)
        h = np.asarray(height, float)
        span = (h - tower.bottom_height) / (tower.top_height - tower.bottom_height)
        w = self.ovalization_mm * (0.5 + 0.5 * span) * np.cos(2 * np.radians(az - self.ovalization_azimuth_deg))
        r = tower.radius(h)
        for b in self.bulges:
            dtheta = np.radians((az - b.azimuth_deg + 180.0) % 360.0 - 180.0)
            s2 = (r * dtheta) ** 2 + (h - b.height) ** 2
            w = w + b.amplitude_mm * np.exp(-0.5 * s2 / b.radius ** 2)
        for sector in self.sectors:
            inside = (az - sector.azimuth_from) % 360.0 < (sector.azimuth_to - sector.azimuth_from) % 360.0
            w = w + np.where(inside, sector.amplitude_mm, 0.0)
        return w

    def axis_offset(self, height):
        """Horizontal offset (m, site frame) of the leaning axis at ``height``, (n, 2)."""
        h = np.asarray(height, float)
        d = self.lean_mm_per_m * 1e-3 * h
        az = np.radians(self.lean_azimuth_deg)
        return np.column_stack([d * np.sin(az), d * np.cos(az)])


NO_DEFORMATION = Deformation(lean_mm_per_m=0.0, ovalization_mm=0.0, bulges=())


@dataclass(frozen=True)
class Camera:
    """A camera: true interior orientation and distortion, and what project.toml states."""

    name: str = "telemar"
    units: str = "mm"
    principal_distance: float = 401.35  # mm, true (TELEMAR 400 mm refocused to about 120 m)
    principal_point: tuple = (0.012, -0.008)  # mm, true
    nominal_principal_distance: float = 401.35  # mm, written to project.toml
    nominal_principal_point: tuple = (0.0, 0.0)
    format: tuple = (180.0, 130.0)  # mm, width, height
    pixel_size: float | None = None  # mm (units = "px")
    image_size: tuple | None = None  # px (units = "px")
    distortion: dict = field(default_factory=lambda: {"K1": 1.2e-8, "K2": -3.0e-13, "K3": 0.0,
                                                      "P1": 2.0e-7, "P2": -1.0e-7})

    @property
    def format_mm(self):
        if self.units == "px":
            return (self.image_size[0] * self.pixel_size, self.image_size[1] * self.pixel_size)
        return tuple(self.format)


def telemar() -> Camera:
    """The paper's camera: TELEMAR, 130 x 180 mm plates, c = 400 mm (refocused)."""
    return Camera()


def digital_24mm() -> Camera:
    """A digital camera: 24 mm lens, 6000 x 4000 pixels of 3.9 um, tens of um of radial distortion."""
    return Camera(name="digital", units="px", principal_distance=24.35, principal_point=(0.021, -0.013),
                  nominal_principal_distance=24.0, nominal_principal_point=(0.0, 0.0), format=(),
                  pixel_size=0.0039, image_size=(6000, 4000),
                  distortion={"K1": 8.0e-5, "K2": -1.5e-7, "K3": 0.0, "P1": 4.0e-6, "P2": -3.0e-6})


@dataclass(frozen=True)
class Network:
    """Camera sites on a circle around the tower, several exposures from each."""

    n_sites: int = 8
    site_distance: float = 120.0  # m from the tower axis
    site_height: float = 1.5  # m above the base
    first_site_azimuth_deg: float = 22.5
    exposure_azimuths_deg: tuple = (-10.0, 10.0)  # pointing relative to the direction of the axis
    exposure_elevations_deg: tuple = (11.0, 27.0, 41.0)
    jitter_deg: float = 0.7  # random pointing scatter
    site_jitter_m: float = 3.0
    max_incidence_deg: float = 72.0  # targets seen more obliquely are not measured
    margin_mm: float = 2.0  # targets this close to the format edge are not measured


@dataclass(frozen=True)
class SurveySpec:
    """Everything that defines a simulated survey; the seed makes it reproducible."""

    name: str = "simulated tower"
    tower: Tower = Tower()
    deformation: Deformation = Deformation()
    camera: Camera = field(default_factory=telemar)
    network: Network = Network()
    n_meridians: int = 36
    n_rings: int = 26
    ring_bottom: float = 10.0  # m, lowest target ring
    ring_top: float = 98.0  # m, highest target ring
    n_missing: int = 0  # targets removed at random (lost or hidden)
    keep: tuple = ()  # targets never removed (besides distance ends and control points)
    noise_sigma: float | None = None  # image noise, camera units; None: the camera's a-priori sigma
    apriori_sigma: float = 0.02  # stated in project.toml, camera units
    blunder_fraction: float = 0.0
    blunder_range: tuple = (20.0, 200.0)  # multiples of the noise sigma
    distances: tuple | None = None  # target pairs; None: two 30-degree chords on the lowest ring
    distance_sigma: float = 0.002  # m
    control: tuple = ()  # target names given as control points
    control_sigma: float = 0.005  # m
    seed: int = 1980


@dataclass
class Survey:
    """A simulated survey: what is handed in, and the truth behind it."""

    spec: SurveySpec
    observations: pd.DataFrame  # station, point, x, y (camera units)
    distances: pd.DataFrame  # from, to, distance, sigma
    control: pd.DataFrame  # point, X, Y, Z, sigma_X, ...
    true_points: pd.DataFrame  # point, meridian, ring, azimuth_deg, height_m, X, Y, Z, ...
    true_stations: pd.DataFrame  # station, site, Xc, Yc, Zc, r11..r33, c, xp, yp, a1..a11
    true_observations: pd.DataFrame  # station, point, x_ideal, y_ideal, noise, blunder (mm)
    noise_sigma: float  # camera units


def target_name(spec: SurveySpec, meridian: int, ring: int) -> str:
    """Name of the target on 1-based ``meridian`` and ``ring``."""
    width = max(2, len(str(max(spec.n_meridians, spec.n_rings))))
    return f"M{meridian:0{width}d}R{ring:0{width}d}"


def distance_pairs(spec: SurveySpec) -> tuple:
    """The measured target pairs: as given, or two chords of 30 degrees on opposite sides of the base ring."""
    if spec.distances is not None:
        return tuple(spec.distances)
    step = max(1, round(spec.n_meridians / 12))
    half = spec.n_meridians // 2
    return ((target_name(spec, 1, 1), target_name(spec, 1 + step, 1)),
            (target_name(spec, 1 + half, 1), target_name(spec, 1 + half + step, 1)))


def _targets(spec: SurveySpec, rng) -> pd.DataFrame:
    tower, deform = spec.tower, spec.deformation
    meridian, ring = np.meshgrid(np.arange(spec.n_meridians), np.arange(spec.n_rings), indexing="ij")
    meridian, ring = meridian.ravel(), ring.ravel()
    azimuth = meridian * 360.0 / spec.n_meridians
    height = spec.ring_bottom + ring * (spec.ring_top - spec.ring_bottom) / max(spec.n_rings - 1, 1)
    names = np.array([target_name(spec, m + 1, r + 1) for m, r in zip(meridian, ring)])
    az = np.radians(azimuth)
    radius = tower.radius(height)
    design = np.column_stack([radius * np.sin(az), radius * np.cos(az), height])
    w_mm = deform.normal_displacement_mm(tower, azimuth, height)
    normal = tower.normal(az, height)
    offset = deform.axis_offset(height)
    true = design + normal * (w_mm[:, None] * 1e-3)
    true[:, :2] += offset
    frame = pd.DataFrame({"point": names, "meridian": meridian + 1, "ring": ring + 1, "azimuth_deg": azimuth,
                          "height_m": height, "X": true[:, 0], "Y": true[:, 1], "Z": true[:, 2],
                          "X_design": design[:, 0], "Y_design": design[:, 1], "Z_design": design[:, 2],
                          "normal_displacement_mm": w_mm,
                          "axis_offset_X_mm": offset[:, 0] * 1e3, "axis_offset_Y_mm": offset[:, 1] * 1e3})
    if spec.n_missing:
        keep_names = {p for pair in distance_pairs(spec) for p in pair} | set(spec.control) | set(spec.keep)
        candidates = np.flatnonzero(~frame["point"].isin(keep_names).to_numpy())
        drop = rng.choice(candidates, size=spec.n_missing, replace=False)
        frame = frame.drop(index=drop).reset_index(drop=True)
    return frame


def _stations(spec: SurveySpec, rng) -> pd.DataFrame:
    net, cam = spec.network, spec.camera
    rows = []
    for site in range(net.n_sites):
        site_az = np.radians(net.first_site_azimuth_deg + site * 360.0 / net.n_sites
                             + rng.uniform(-3.0, 3.0))
        dist = net.site_distance + rng.uniform(-net.site_jitter_m, net.site_jitter_m)
        centre = np.array([dist * np.sin(site_az), dist * np.cos(site_az),
                           net.site_height + rng.uniform(-0.5, 0.5)])
        towards_axis = site_az + np.pi
        k = 0
        for elev in net.exposure_elevations_deg:
            for daz in net.exposure_azimuths_deg:
                k += 1
                az = towards_axis + np.radians(daz + rng.normal(0.0, net.jitter_deg))
                el = np.radians(elev + rng.normal(0.0, net.jitter_deg))
                view = np.array([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)])
                T = geometry.rotation_looking_along(view, swing_rad=np.radians(rng.normal(0.0, net.jitter_deg)))
                c = cam.principal_distance
                xp, yp = cam.principal_point
                a = geometry.dlt_from_physical(T, centre, c, xp, yp)
                row = {"station": f"S{site + 1}-{k}", "site": site + 1, "camera": cam.name,
                       "Xc": centre[0], "Yc": centre[1], "Zc": centre[2]}
                row |= {f"r{i + 1}{j + 1}": T[i, j] for i in range(3) for j in range(3)}
                row |= {"c": c, "xp": xp, "yp": yp}
                row |= {f"a{i + 1}": a[i] for i in range(11)}
                rows.append(row)
    return pd.DataFrame(rows)


def occluded(tower: Tower, centre, targets) -> np.ndarray:
    """True where the segment camera -> target crosses the (design) shell before the target."""
    # work in a frame centred on the axis at the base; the lean is a few cm and ignored here
    C = np.asarray(centre, float)
    P = np.asarray(targets, float)
    D = P - C
    r0, cc, zt = tower.throat_radius, tower.c, tower.throat_height
    k = r0 ** 2 / cc ** 2
    qa = D[:, 0] ** 2 + D[:, 1] ** 2 - k * D[:, 2] ** 2
    qb = 2 * (C[0] * D[:, 0] + C[1] * D[:, 1] - k * (C[2] - zt) * D[:, 2])
    qc = C[0] ** 2 + C[1] ** 2 - r0 ** 2 - k * (C[2] - zt) ** 2
    disc = qb ** 2 - 4 * qa * qc
    hit = np.zeros(len(P), bool)
    ok = disc > 0
    sq = np.sqrt(np.where(ok, disc, 0.0))
    for sign in (-1.0, 1.0):
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (-qb + sign * sq) / (2 * qa)
        z = C[2] + t * D[:, 2]
        hit |= ok & (t > 1e-6) & (t < 0.995) & (z >= tower.bottom_height) & (z <= tower.top_height)
    return hit


def _observe(spec: SurveySpec, targets: pd.DataFrame, stations: pd.DataFrame) -> pd.DataFrame:
    cam, net, tower = spec.camera, spec.network, spec.tower
    X = targets[["X", "Y", "Z"]].to_numpy()
    normals = tower.normal(np.radians(targets["azimuth_deg"].to_numpy()), targets["height_m"].to_numpy())
    half_w, half_h = cam.format_mm[0] / 2 - net.margin_mm, cam.format_mm[1] / 2 - net.margin_mm
    cos_max = np.cos(np.radians(net.max_incidence_deg))
    chunks = []
    for s in progress(stations.itertuples(index=False), "simulating exposures", total=len(stations)):
        T = np.array([[getattr(s, f"r{i}{j}") for j in (1, 2, 3)] for i in (1, 2, 3)])
        centre = np.array([s.Xc, s.Yc, s.Zc])
        xy, den = geometry.project_physical(X, T, centre, s.c, s.xp, s.yp)
        to_cam = centre - X
        to_cam /= np.linalg.norm(to_cam, axis=1, keepdims=True)
        seen = ((den < 0) & (np.abs(xy[:, 0]) < half_w) & (np.abs(xy[:, 1]) < half_h)
                & (np.sum(normals * to_cam, axis=1) > cos_max))
        idx = np.flatnonzero(seen)
        idx = idx[~occluded(tower, centre, X[idx])]
        chunks.append(pd.DataFrame({"station": s.station, "point": targets["point"].to_numpy()[idx],
                                    "x_ideal": xy[idx, 0], "y_ideal": xy[idx, 1]}))
    return pd.concat(chunks, ignore_index=True)


def expected_redundancy(n_observations: int, n_stations: int, n_points: int, n_distances: int,
                        n_distortion: int = 5) -> int:
    """Redundancy of the self-calibrating free network (eq. 3.9's denominator).

    Observations: 2 per image point, 2 constraints (F1, F2) per station, the
    distances; unknowns: 11 per station, 3 per point, the distortion terms,
    less the datum defect (7, or 6 once a distance fixes the scale).
    """
    defect = 7 - (1 if n_distances else 0)
    return (2 * n_observations + 2 * n_stations + n_distances
            - (11 * n_stations + 3 * n_points + n_distortion - defect))


def simulate(spec: SurveySpec) -> Survey:
    """Build the survey of ``spec``: observations as handed in, and the truth."""
    rng = np.random.default_rng(spec.seed)
    targets = _targets(spec, rng)
    stations = _stations(spec, rng)
    obs = _observe(spec, targets, stations)
    cam = spec.camera
    scale = 1.0 if cam.units == "mm" else cam.pixel_size
    noise_sigma = spec.apriori_sigma if spec.noise_sigma is None else spec.noise_sigma

    xp = np.take(stations.set_index("station")["xp"].to_numpy(),
                 pd.Categorical(obs["station"], categories=stations["station"]).codes)
    yp = np.take(stations.set_index("station")["yp"].to_numpy(),
                 pd.Categorical(obs["station"], categories=stations["station"]).codes)
    ideal = obs[["x_ideal", "y_ideal"]].to_numpy()
    measured = distortion.distort(ideal, xp, yp, cam.distortion)
    noise = rng.normal(0.0, noise_sigma * scale, size=measured.shape)
    blunder = np.zeros_like(measured)
    n_blunders = int(round(spec.blunder_fraction * len(obs)))
    is_blunder = np.zeros(len(obs), bool)
    if n_blunders:
        # a stream of its own, so that a survey with blunders shares everything else with its clean twin
        brng = np.random.default_rng([spec.seed, 1])
        pick = brng.choice(len(obs), size=n_blunders, replace=False)
        size = brng.uniform(*spec.blunder_range, size=n_blunders) * noise_sigma * scale
        angle = brng.uniform(0, 2 * np.pi, size=n_blunders)
        blunder[pick] = np.column_stack([size * np.cos(angle), size * np.sin(angle)])
        is_blunder[pick] = True
    plate = measured + noise + blunder
    if cam.units == "px":
        x, y = geometry.mm_to_px(plate[:, 0], plate[:, 1], cam.pixel_size, cam.image_size)
    else:
        x, y = plate[:, 0], plate[:, 1]
    observations = pd.DataFrame({"station": obs["station"], "point": obs["point"], "x": x, "y": y})
    true_obs = obs.assign(x_distorted=measured[:, 0], y_distorted=measured[:, 1],
                          noise_x=noise[:, 0], noise_y=noise[:, 1], blunder_x=blunder[:, 0],
                          blunder_y=blunder[:, 1], blunder=is_blunder)

    pts = targets.set_index("point")
    rows = []
    for a, b in distance_pairs(spec):
        true_d = float(np.linalg.norm(pts.loc[a, ["X", "Y", "Z"]].to_numpy(float)
                                      - pts.loc[b, ["X", "Y", "Z"]].to_numpy(float)))
        rows.append({"from": a, "to": b, "distance": true_d + rng.normal(0.0, spec.distance_sigma),
                     "sigma": spec.distance_sigma, "true_distance": true_d})
    distances = pd.DataFrame(rows, columns=["from", "to", "distance", "sigma", "true_distance"])
    ctrl = pts.loc[list(spec.control), ["X", "Y", "Z"]].to_numpy(float).reshape(-1, 3)
    ctrl = ctrl + rng.normal(0.0, spec.control_sigma, size=ctrl.shape)
    control = pd.DataFrame({"point": list(spec.control), "X": ctrl[:, 0], "Y": ctrl[:, 1], "Z": ctrl[:, 2],
                            "sigma_X": spec.control_sigma, "sigma_Y": spec.control_sigma,
                            "sigma_Z": spec.control_sigma})
    return Survey(spec=spec, observations=observations, distances=distances, control=control,
                  true_points=targets, true_stations=stations, true_observations=true_obs,
                  noise_sigma=noise_sigma)


# ---------------------------------------------------------------------------------------------
# writing a project folder


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return repr(float(value)) if isinstance(value, float) else str(value)


def project_toml(survey: Survey, project: dict, extra_tables: dict | None = None) -> str:
    """project.toml text for a simulated survey (the camera's nominal values, a-priori sigma)."""
    cam = survey.spec.camera
    lines = ["# Simulated survey written by pipeline.simulate; the truth is in truth/.", "[project]"]
    lines += [f"{k} = {_toml_value(v)}" for k, v in project.items()]
    lines += ["", f"[camera.{cam.name}]", f"units = {_toml_value(cam.units)}",
              f"principal_distance = {_toml_value(float(cam.nominal_principal_distance))}",
              f"principal_point = {_toml_value([float(v) for v in cam.nominal_principal_point])}"]
    if cam.units == "mm":
        lines.append(f"format = {_toml_value([float(v) for v in cam.format])}")
    else:
        lines += [f"pixel_size = {_toml_value(float(cam.pixel_size))}",
                  f"image_size = {_toml_value([int(v) for v in cam.image_size])}"]
    lines += [f"sigma = {_toml_value(float(survey.spec.apriori_sigma))}", "", "[stations]",
              f"camera = {_toml_value(cam.name)}"]
    for table, values in (extra_tables or {}).items():
        lines += ["", f"[{table}]"] + [f"{k} = {_toml_value(v)}" for k, v in values.items()]
    return "\n".join(lines) + "\n"


def _write_csv(frame: pd.DataFrame, path: Path):
    frame.to_csv(path, index=False, float_format="%.10g", lineterminator="\n")


def write_project(survey: Survey, folder: Path, project: dict, extra_tables: dict | None = None, observations=True):
    """Write the project folder and ``truth/`` beside its inputs (``observations`` false: a project of photographs)."""
    folder = Path(folder)
    (folder / "truth").mkdir(parents=True, exist_ok=True)
    (folder / "project.toml").write_text(project_toml(survey, project, extra_tables))
    obs = survey.observations.copy()
    obs["x"] = obs["x"].round(4 if survey.spec.camera.units == "px" else 5)
    obs["y"] = obs["y"].round(4 if survey.spec.camera.units == "px" else 5)
    if observations:
        _write_csv(obs, folder / "observations.csv")
    if len(survey.distances):
        d = survey.distances[["from", "to", "distance", "sigma"]].copy()
        d["distance"] = d["distance"].round(4)
        _write_csv(d, folder / "distances.csv")
    if len(survey.control):
        _write_csv(survey.control, folder / "control.csv")
    truth = folder / "truth"
    _write_csv(survey.true_points, truth / "points.csv")
    _write_csv(survey.true_stations, truth / "stations.csv")
    _write_csv(survey.true_observations, truth / "observations.csv")
    _write_csv(survey.distances, truth / "distances.csv")
    record = {"spec": dataclasses.asdict(survey.spec), "noise_sigma": survey.noise_sigma,
              "frame": "site frame: X east, Y north, Z up, m; origin on the tower axis at the base",
              "azimuth": "bearing of the meridian, degrees clockwise from north (+Y) seen from above"}
    (truth / "truth.json").write_text(json.dumps(record, indent=2, default=_plain) + "\n")


def _plain(value):
    if isinstance(value, (np.integer, np.floating)):
        return value.item()
    raise TypeError(type(value).__name__)


# ---------------------------------------------------------------------------------------------
# the committed sample project


RMS_RESIDUAL_TARGET_UM = 18.6  # the paper's RMS residual (section 5)
AZIMUTH_REFERENCE = "M01R13"  # the northern meridian at mid-height: azimuth 0 of cet-iasi
# the samples' control: five low targets (13.5 m above the base) coordinated by total station in the levelled
# site frame, as a real survey has them; seen by 3 or more photographs in at least one of the two epochs
SAMPLE_CONTROL = ("M07R02", "M13R02", "M21R02", "M25R02", "M34R02")
SAMPLE_CONTROL_SIGMA = 0.003  # m per coordinate: a total station at 40-60 m


def cet_iasi_spec() -> SurveySpec:
    """The paper's field configuration (section 5): 932 targets, TELEMAR plates, 8 sites at 120 m.

    The noise is chosen so that the self-calibrating adjustment's RMS residual
    comes out at the paper's 18.6 um: sigma = 18.6 um * sqrt(2 N / r).
    """
    base = SurveySpec(name="CET Iasi cooling tower (simulated)", n_missing=4, keep=(AZIMUTH_REFERENCE,),
                      noise_sigma=0.02, seed=1980)
    first = simulate(base)
    n_obs = len(first.observations)
    r = expected_redundancy(n_obs, len(first.true_stations), len(first.true_points), len(first.distances))
    sigma = round(RMS_RESIDUAL_TARGET_UM * 1e-3 * np.sqrt(2 * n_obs / r), 5)
    return dataclasses.replace(base, noise_sigma=sigma, apriori_sigma=sigma)


def cet_iasi_1985_spec() -> SurveySpec:
    """A second, SIMULATED epoch of the cet-iasi tower six years on: the same targets and camera, a new
    set-up of the camera sites (rotated 12.5 degrees, other exposure elevations, its own noise), and a
    known change of the shell: the bulge at azimuth 45 deg, 30 m grows by 150 mm and spreads (6 to 8 m),
    the dent at 200 deg, 60 m deepens by 120 mm, a new dent of 120 mm (6 m) at azimuth 250 deg, 50 m, and
    the axis leans 0.05 mm/m further."""
    base = cet_iasi_spec()
    d = base.deformation
    grown = dataclasses.replace(
        d, lean_mm_per_m=d.lean_mm_per_m + 0.05,
        bulges=(dataclasses.replace(d.bulges[0], amplitude_mm=d.bulges[0].amplitude_mm + 150.0, radius=8.0),
                dataclasses.replace(d.bulges[1], amplitude_mm=d.bulges[1].amplitude_mm - 120.0))
        + d.bulges[2:] + (Bulge(250.0, 50.0, -120.0, 6.0),))
    network = dataclasses.replace(base.network, first_site_azimuth_deg=base.network.first_site_azimuth_deg - 12.5,
                                  exposure_elevations_deg=(13.0, 29.0, 43.0))
    return dataclasses.replace(base, name="CET Iasi cooling tower, second epoch (simulated)", deformation=grown,
                               network=network, seed=1985)


def true_displacements(earlier: Survey, later: Survey) -> pd.DataFrame:
    """Per target of both surveys: the true displacement (mm, tower frame) and its component along the
    design's outward normal, later minus earlier; and ``shape_change_normal_mm``, that component after
    the similarity (shifts, rotations, scale) that best fits the displacements of the targets whose shell
    did not change (moved by the lean alone) is taken off: what a comparison in a datum of the targets
    themselves can see (a tilt of the whole tower it cannot)."""
    a = earlier.true_points.set_index("point")
    b = later.true_points.set_index("point")
    common = a.index.intersection(b.index)
    a, b = a.loc[common], b.loc[common]
    dX = b[["X", "Y", "Z"]].to_numpy() - a[["X", "Y", "Z"]].to_numpy()
    n = later.spec.tower.normal(np.radians(a["azimuth_deg"].to_numpy()), a["height_m"].to_numpy())
    X1 = a[["X", "Y", "Z"]].to_numpy()
    still = np.abs(b["normal_displacement_mm"].to_numpy() - a["normal_displacement_mm"].to_numpy()) < 1.0
    s, R, t = geometry.similarity(X1[still] + dX[still], X1[still], with_scale=True)
    shape = s * (X1 + dX) @ R.T + t - X1
    return pd.DataFrame({"point": common, "azimuth_deg": a["azimuth_deg"].to_numpy(), "height_m": a["height_m"].to_numpy(),
                         "dX_mm": dX[:, 0] * 1e3, "dY_mm": dX[:, 1] * 1e3, "dZ_mm": dX[:, 2] * 1e3,
                         "normal_displacement_mm": np.einsum("ni,ni->n", dX, n) * 1e3,
                         "shape_change_normal_mm": np.einsum("ni,ni->n", shape, n) * 1e3})


def with_total_station_control(survey: Survey, names: tuple, sigma: float) -> Survey:
    """The survey with ``names`` coordinated in the levelled site frame (the truth plus noise of ``sigma`` m per
    coordinate, from a random stream of its own: the image observations stay those of the survey)."""
    rng = np.random.default_rng([survey.spec.seed, 2])
    truth = survey.true_points.set_index("point").loc[list(names), ["X", "Y", "Z"]].to_numpy(float)
    measured = truth + rng.normal(0.0, sigma, size=truth.shape)
    control = pd.DataFrame({"point": list(names), "X": measured[:, 0], "Y": measured[:, 1], "Z": measured[:, 2],
                            "sigma_X": sigma, "sigma_Y": sigma, "sigma_Z": sigma})
    return dataclasses.replace(survey, control=control, spec=dataclasses.replace(survey.spec, control=tuple(names),
                                                                                  control_sigma=sigma))


def sample_tables(tower: Tower) -> dict:
    """The samples' project.toml tables beyond the camera: calibration, design, tolerance, fit."""
    return {
        # one camera, focused once (section 5): one interior orientation for all its photographs
        "calibration": {"interior": "per-camera", "distortion": ["K1", "K2", "K3", "P1", "P2"]},
        "design": {"shape": "hyperboloid", "throat_radius": tower.throat_radius, "c": tower.c,
                   "throat_height": tower.throat_height, "bottom_height": tower.bottom_height,
                   "top_height": tower.top_height, "wall_thickness": tower.wall_thickness},
        "tolerance": {"deviation_mm": 70.0,
                      "source": "half the mid-shell wall thickness (0.14 m), below 100 mm; "
                                "Gould & Kraetzig, Cooling Tower Structures"},
        "fit": {"azimuth_reference_target": AZIMUTH_REFERENCE, "azimuth_sense": "clockwise"},
    }


def write_scenario(name: str, folder: Path):
    """Write a named sample project (``cet-iasi``, ``cet-iasi-1985``) into ``folder``."""
    if name not in ("cet-iasi", "cet-iasi-1985"):
        raise ValueError(f"unknown scenario {name!r}; known: cet-iasi, cet-iasi-1985")
    first = simulate(cet_iasi_spec())
    survey = first if name == "cet-iasi" else simulate(cet_iasi_1985_spec())
    survey = with_total_station_control(survey, SAMPLE_CONTROL, SAMPLE_CONTROL_SIGMA)
    tower = survey.spec.tower
    project = {"name": "CET Iasi cooling tower (simulated survey)", "site": "CET Iasi, Romania",
               "tower": "natural-draught cooling tower", "epoch": "1979-06-14", "simulated": True,
               "description": ("SIMULATED survey reproducing the field configuration of Barbalata (1980), "
                               "section 5: TELEMAR 130 x 180 mm plates, c = 400 mm refocused for 120 m, "
                               "eight camera sites on a circle about 120 m from the tower, six plates per "
                               "site, 932 targets; five low targets coordinated by total station in the levelled "
                               "site frame (3 mm). Known truth in truth/.")}
    if name == "cet-iasi-1985":
        project |= {"epoch": "1985-06-12", "description": (
            "SIMULATED second epoch of the simulated cet-iasi survey: the same targets and camera, the camera "
            "sites set up again (rotated 12.5 degrees, other elevations, new noise), and a known change of "
            "the shell since 1979: a bulge grown by 150 mm, a dent deepened by 120 mm, a new 120 mm dent, 0.05 mm/m "
            "more lean. Known "
            "truth in truth/ (truth/displacements.csv: the true movement since 1979).")}
    extra = sample_tables(tower)
    if name == "cet-iasi-1985":
        extra["monitoring"] = {"previous": "../cet-iasi"}
    write_project(survey, folder, project, extra)
    if name == "cet-iasi-1985":
        true_displacements(first, survey).to_csv(Path(folder) / "truth" / "displacements.csv", index=False,
                                                 float_format="%.6g")
