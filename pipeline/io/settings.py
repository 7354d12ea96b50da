"""project.toml as typed settings: one frozen dataclass per table, every default in one place.

Each table of ``project.toml`` is a frozen dataclass below; its fields are the
table's keys, and each field's metadata (:func:`key`) holds the kind, unit,
description, choices and allowed range.  That one table of keys drives the
validation at load (unknown keys are errors naming the nearest known one), the
cross-key checks, the defaults and the README's reference
(``python -m pipeline keys``).  A project's file holds only its overrides.

:func:`load_settings` returns a :class:`Settings`; :meth:`Settings.table_records`
gives each table as plain JSON values, which the command line writes to
``<build>/settings/<table>.json`` so that Make can make every stage depend on
the tables it reads and nothing else (docs/architecture.md).
"""

from __future__ import annotations

import dataclasses
import datetime
import difflib
import math
import tomllib
from pathlib import Path
from typing import Any

from ..core.camera.distortion import TERMS as DISTORTION_TERMS
from ..errors import PipelineError

REQUIRED = dataclasses.MISSING


def key(default=None, *, kind: str, doc: str, unit: str = "", choices: tuple = (), low=None, high=None,
        low_open: bool = False, high_open: bool = False):
    """A key of project.toml: a dataclass field with its kind, unit, meaning and allowed range.

    ``kind`` is one of "str", "float", "int", "bool", "date", "pair", "list[str]", "table[str]";
    ``low``/``high`` bound numbers (and every number of a pair), open where ``low_open``/``high_open``.
    """
    meta = {"kind": kind, "doc": doc, "unit": unit, "choices": tuple(choices), "low": low, "high": high,
            "low_open": low_open, "high_open": high_open}
    if default is REQUIRED:
        return dataclasses.field(metadata=meta | {"required": True})
    if isinstance(default, (list, dict)):
        return dataclasses.field(default_factory=lambda: type(default)(default), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


POSITIVE = dict(low=0.0, low_open=True)
# an image coordinate's sigma as a share of the format's diagonal: 1e-8 is a hundredth of the best
# comparator's (about 1 um on 230 mm), 1e-2 a measurement that no longer locates a target; outside, a sigma
# is a typing error and would make the normal equations singular
SIGMA_SHARE_OF_FORMAT = (1e-8, 1e-2)


@dataclasses.dataclass(frozen=True, kw_only=True)
class ProjectInfo:
    """``[project]``: what the report's cover says."""

    name: str = key(REQUIRED, kind="str", doc="shown on the report")
    site: str = key("", kind="str", doc="plant and location")
    epoch: str = key(REQUIRED, kind="date", doc="date of the photography, ISO 8601 (a TOML date-time: its day)")
    tower: str = key("", kind="str", doc="tower identifier at the site")
    simulated: bool = key(False, kind="bool", doc="true for a simulated survey (stated on the report)")
    description: str = key("", kind="str", doc="free text: method, conditions, weather, operating state")
    weather: str = key("", kind="str", doc="the weather during the photography (wind, temperature; on the cover)")
    sun: str = key("", kind="str", doc="the sun on the shell during the photography (a heated side bends it)")
    operating_state: str = key("", kind="str", doc="the tower's state: in service, shut down, since when (cover)")


@dataclasses.dataclass(frozen=True, kw_only=True)
class Camera:
    """``[camera.<name>]``: one camera, its units, nominal interior, format and a-priori precision."""

    units: str = key(REQUIRED, kind="str", doc="coordinate units of observations.csv for this camera",
                     choices=("mm", "px"))
    principal_distance: float = key(REQUIRED, kind="float", unit="mm", doc="c, nominal or precalibrated",
                                    **POSITIVE)
    principal_point: tuple = key((0.0, 0.0), kind="pair", unit="mm",
                                 doc="xp, yp from the plate centre, x right, y up")
    format: tuple | None = key(None, kind="pair", unit="mm", doc="plate width, height (units = \"mm\")",
                               **POSITIVE)
    pixel_size: float | None = key(None, kind="float", unit="mm", doc="pixel pitch (units = \"px\")", **POSITIVE)
    image_size: tuple | None = key(None, kind="pair", unit="px", doc="image width, height (units = \"px\")",
                                   **POSITIVE)
    sigma: float = key(REQUIRED, kind="float", unit="units",
                       doc="a-priori standard deviation of one image coordinate; between 1e-8 and 1e-2 of the "
                           "format's diagonal", **POSITIVE)
    sigma_principal_distance: float | None = key(
        None, kind="float", unit="mm", doc="a-priori sigma of c for the calibrate stage (default: c free)",
        **POSITIVE)
    sigma_principal_point: float | None = key(
        None, kind="float", unit="mm", doc="a-priori sigma of xp and yp for the calibrate stage (default: free)",
        **POSITIVE)
    K1: float = key(0.0, kind="float", unit="mm^-2", doc="a-priori value of K1 (eq. 3.1); held at it when not "
                    "estimated")
    K2: float = key(0.0, kind="float", unit="mm^-4", doc="a-priori value of K2 (eq. 3.1); held at it when not "
                    "estimated")
    K3: float = key(0.0, kind="float", unit="mm^-6", doc="a-priori value of K3 (eq. 3.1); held at it when not "
                    "estimated")
    P1: float = key(0.0, kind="float", unit="mm^-1", doc="a-priori value of P1 (eq. 3.1); held at it when not "
                    "estimated")
    P2: float = key(0.0, kind="float", unit="mm^-1", doc="a-priori value of P2 (eq. 3.1); held at it when not "
                    "estimated")
    sigma_K1: float | None = key(None, kind="float", unit="mm^-2", doc="a-priori sigma of K1 (default: free when "
                                 "estimated)", **POSITIVE)
    sigma_K2: float | None = key(None, kind="float", unit="mm^-4", doc="a-priori sigma of K2 (default: free when "
                                 "estimated)", **POSITIVE)
    sigma_K3: float | None = key(None, kind="float", unit="mm^-6", doc="a-priori sigma of K3 (default: free when "
                                 "estimated)", **POSITIVE)
    sigma_P1: float | None = key(None, kind="float", unit="mm^-1", doc="a-priori sigma of P1 (default: free when "
                                 "estimated)", **POSITIVE)
    sigma_P2: float | None = key(None, kind="float", unit="mm^-1", doc="a-priori sigma of P2 (default: free when "
                                 "estimated)", **POSITIVE)

    @property
    def format_mm(self) -> tuple[float, float]:
        """Plate width and height in mm (derived from the image size for a pixel camera)."""
        if self.units == "px":
            return (self.image_size[0] * self.pixel_size, self.image_size[1] * self.pixel_size)
        return self.format

    @property
    def unit_mm(self) -> float:
        """Millimetres per unit of observations.csv (1 for plate mm, the pixel pitch for pixels)."""
        return 1.0 if self.units == "mm" else self.pixel_size

    @property
    def sigma_mm(self) -> float:
        """The a-priori sigma of one image coordinate in plate mm."""
        return self.sigma * self.unit_mm

    def distortion(self) -> dict[str, float]:
        """The a-priori K1..P2 (eq. 3.1, mm-based units)."""
        return {t: getattr(self, t) for t in DISTORTION_TERMS}

    def distortion_sigma(self, term: str) -> float | None:
        """The a-priori sigma of one term, None where the term is free."""
        return getattr(self, f"sigma_{term}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class Stations:
    """``[stations]``: which camera took each photograph."""

    camera: str | None = key(None, kind="str", doc="camera of every station not listed in camera_of")
    camera_of: dict = key({}, kind="table[str]", doc="per-station camera: station = camera name")


@dataclasses.dataclass(frozen=True, kw_only=True)
class Calibration:
    """``[calibration]``: the self-calibrating adjustment (calibrate stage)."""

    interior: str = key("per-station", kind="str", choices=("per-station", "per-camera"),
                        doc="interior orientation per photograph or per camera")
    distortion: tuple = key(DISTORTION_TERMS, kind="list[str]", choices=DISTORTION_TERMS,
                            doc="terms of eq. 3.1 to estimate")
    correlation_limit: float = key(0.98, kind="float", low=0.0, high=1.0, low_open=True,
                                   doc="warn when two calibration parameters correlate beyond this (not "
                                       "separable by the network)")
    distortion_at: str = key("adjusted", kind="str", choices=("adjusted", "measured"),
                             doc="eq. 3.1 as a condition on the adjusted image coordinates (Gauss-Helmert: no "
                                 "bias from the noise) or evaluated at the measured ones (the paper's, DBAT's)")


@dataclasses.dataclass(frozen=True, kw_only=True)
class Adjustment:
    """``[adjustment]``: the block adjustments (triangulate and calibrate stages)."""

    # below 1e3 the constraints no longer hold the interior orientation (k = 1: 50 of the sample's observations
    # rejected, k = 1e-3: a distance contradicted); above 1e9 the normal equations lose the digits of the
    # observations in float64 (1e10: no convergence in calibrate, 1e12: not positive definite); docs/robust.md
    constraint_weight: float = key(1e8, kind="float", doc="k of eq. 2.10: weight of each DLT constraint relative "
                                   "to one image coordinate", low=1e3, high=1e9)
    max_iterations: int = key(30, kind="int", low=1, high=1000,
                              doc="Gauss-Newton iterations at most, per adjustment")
    reject_blunders: bool = key(True, kind="bool", doc="data snooping: reject gross errors in rounds")
    alpha: float = key(0.001, kind="float", low=1e-9, high=0.1,
                       doc="significance level of the blunder test, per image point")


@dataclasses.dataclass(frozen=True, kw_only=True)
class Design:
    """``[design]``: the design meridian of the shell (fit stage)."""

    shape: str | None = key(None, kind="str", doc="design meridian",
                            choices=("hyperboloid", "two-hyperbolas", "meridian-table"))
    throat_radius: float | None = key(None, kind="float", unit="m", doc="radius at the throat", **POSITIVE)
    c: float | None = key(None, kind="float", unit="m", doc="imaginary semi-axis of the hyperboloid (shape = "
                          "hyperboloid)", **POSITIVE)
    c_lower: float | None = key(None, kind="float", unit="m", doc="c below the throat (shape = two-hyperbolas)",
                                **POSITIVE)
    c_upper: float | None = key(None, kind="float", unit="m", doc="c above the throat (shape = two-hyperbolas)",
                                **POSITIVE)
    meridian_table: str | None = key(None, kind="str", doc="CSV of height_m, radius_m (shape = meridian-table)")
    throat_height: float | None = key(None, kind="float", unit="m", doc="height of the throat above the base")
    bottom_height: float | None = key(None, kind="float", unit="m",
                                      doc="height of the shell's lower edge above the base")
    top_height: float | None = key(None, kind="float", unit="m", doc="height of the shell's upper edge above the "
                                   "base")
    wall_thickness: float | None = key(None, kind="float", unit="m", doc="design wall thickness of the shell "
                                       "(mid-shell)", **POSITIVE)

    REQUIRED_BY_SHAPE = {"hyperboloid": ("throat_radius", "c", "throat_height"),
                         "two-hyperbolas": ("throat_radius", "c_lower", "c_upper", "throat_height"),
                         "meridian-table": ("meridian_table", "throat_height"), None: ()}


@dataclasses.dataclass(frozen=True, kw_only=True)
class Tolerance:
    """``[tolerance]``: the allowed deviation from design and the local limits (fit stage)."""

    deviation_mm: float | None = key(None, kind="float", unit="mm", doc="allowed deviation from design; default: "
                                     "the smaller of half the wall thickness and 100 mm", **POSITIVE)
    source: str = key("", kind="str", doc="where the tolerance comes from (printed on the report)")
    confidence: float = key(0.95, kind="float", doc="a target is beyond tolerance where its deviation exceeds "
                            "the tolerance at this one-sided confidence (by more than k sigma), possibly beyond "
                            "where the tolerance lies within its interval", low=0.5, high=0.9999)
    # local imperfections (docs/fit.md "Local imperfections"); the gauges of EN 1993-1-6:2007 8.4.4 by default
    local_gauge_m: float | None = key(None, kind="float", unit="m", doc="length of the straight gauge along the "
                                      "meridian; default: EN 1993-1-6's l_gx = 4 sqrt(r t), r the throat radius, t "
                                      "the design wall thickness", low=0.0, high=200.0, low_open=True)
    local_ring_gauge_m: float | None = key(None, kind="float", unit="m", doc="length (arc) of the circular template "
                                           "along the ring; default: EN 1993-1-6's l_gtheta = 2.3 (l^2 r t)^(1/4), "
                                           "at most r (l the meridional length of the shell)", low=0.0, high=200.0,
                                           low_open=True)
    local_quality_class: str = key("A", kind="str", choices=("A", "B", "C"), doc="fabrication tolerance quality "
                                   "class of EN 1993-1-6 Table 8.4 for the default local limit (U_0,max 0.006, "
                                   "0.010, 0.016)")
    local_limit_mm: float | None = key(None, kind="float", unit="mm", doc="allowed local imperfection (both "
                                       "directions); default: U_0,max of the quality class times each gauge",
                                       low=0.0, high=1000.0, low_open=True)
    local_source: str = key("", kind="str", doc="where local_limit_mm comes from (printed on the report)")
    slope_change_limit_percent: float = key(1.5, kind="float", unit="%", doc="allowed local change of the "
                                            "meridian slope (Gould & Kraetzig, Cooling Tower Structures)", low=0.0,
                                            high=20.0, low_open=True)


@dataclasses.dataclass(frozen=True, kw_only=True)
class FitSettings:
    """``[fit]``: the hyperboloid fit and the tower frame (fit stage)."""

    azimuth_reference_target: str | None = key(None, kind="str",
                                               doc="target whose direction from the axis is azimuth 0")
    azimuth_reference_station: str | None = key(None, kind="str",
                                                doc="station whose direction from the axis is azimuth 0")
    azimuth_reference_bearing: float | None = key(None, kind="float", unit="deg",
                                                  doc="azimuth 0 as a bearing in the object frame")
    azimuth_sense: str = key("clockwise", kind="str", choices=("clockwise", "anticlockwise"),
                             doc="sense of increasing azimuth, seen from above")
    north_azimuth_deg: float | None = key(None, kind="float", unit="deg", low=0.0, high=360.0, high_open=True,
                                          doc="the azimuth (in this convention) of north, drawn on the plan")
    outlier_k: float = key(5.0, kind="float", doc="isolated targets off the shell, excluded from the fit: sigma "
                           "level of the test of a target's deviation against the median of its 8 neighbours' "
                           "(docs/fit.md)", low=2.0, high=100.0)


@dataclasses.dataclass(frozen=True, kw_only=True)
class Monitoring:
    """``[monitoring]``: this survey repeats an earlier one of the same tower (compare stage)."""

    previous: str | None = key(None, kind="str", doc="the earlier epoch's project folder, relative to this one or "
                               "absolute (the chain is checked: docs/compare.md)")
    alpha: float = key(0.001, kind="float", low=1e-9, high=0.1, doc="significance level of the global congruence "
                       "test")
    alpha0: float = key(0.001, kind="float", low=1e-9, high=0.1, doc="significance level of each target's test")
    power: float = key(0.8, kind="float", low=0.5, high=0.99, doc="power of the minimal detectable displacement")
    stable: tuple = key((), kind="list[str]", doc="targets known to be stable (the first datum of the comparison; "
                        "default: all common targets)")


@dataclasses.dataclass(frozen=True, kw_only=True)
class Conclusions:
    """``[conclusions]``: the intervals to the next survey that the report's conclusions state (report stage).

    No standard is cited for the defaults: they are the project's choice, stated so on the report unless
    ``interval_source`` names where the intervals come from (docs/report.md, "Conclusions")."""

    survey_interval_years: float = key(5.0, kind="float", unit="years", low=0.0, high=50.0, low_open=True,
                                       doc="interval to the next survey without a zone of concern; the default is a "
                                           "project choice, not from a standard: set it with the owner")
    survey_interval_concern_years: float = key(1.0, kind="float", unit="years", low=0.0, high=50.0, low_open=True,
                                               doc="interval to the next survey with a zone of concern (beyond or "
                                                   "possibly beyond a limit, significant movement); a project choice "
                                                   "as above, at most survey_interval_years")
    interval_source: str = key("", kind="str", doc="where the intervals come from (printed on the report)")


CHANNELS = ("green", "red", "blue", "luminance")  # [measure] channel; luminance is the ITU-R 601 luma


@dataclasses.dataclass(frozen=True, kw_only=True)
class MeasureSettings:
    """``[measure]``: the targets found in the photographs of ``images/`` (measure stage, docs/measure.md)."""

    polarity: str = key("dark", kind="str", choices=("dark", "bright"),
                        doc="dark targets on a light ground, or bright (retro-reflective) ones on a dark ground")
    channel: str = key("green", kind="str", choices=CHANNELS,
                       doc="the colour channel measured in a colour photograph (one channel: the lens's lateral "
                       "chromatic aberration images each at its own scale); grey photographs are read as they are")
    diameter: float | None = key(None, kind="float", unit="m", doc="target diameter where targets.csv has no "
                                 "diameter column (for the perspective eccentricity of the centres)", **POSITIVE)
    min_diameter_px: float = key(5.0, kind="float", unit="px", low=3.0, high=1000.0,
                                 doc="smallest target image (its minor axis)")
    max_diameter_px: float = key(100.0, kind="float", unit="px", low=5.0, high=2000.0,
                                 doc="largest target image (its major axis)")
    min_contrast: float = key(20.0, kind="float", unit="grey levels (of 255)", low=1.0, high=250.0,
                              doc="contrast between a target and its ground, at least")
    leave_out_unoriented: bool = key(False, kind="bool", doc="a photograph that its seeds cannot orient is left "
                                     "out (listed in the summary and the report) instead of stopping the stage")


# table name in project.toml -> its dataclass (``camera`` holds one Camera per name)
TABLES: dict[str, type] = {"project": ProjectInfo, "camera": Camera, "stations": Stations,
                           "calibration": Calibration, "adjustment": Adjustment, "design": Design,
                           "tolerance": Tolerance, "fit": FitSettings, "monitoring": Monitoring,
                           "conclusions": Conclusions, "measure": MeasureSettings}
REQUIRED_TABLES = ("project", "camera", "stations")


@dataclasses.dataclass(frozen=True, kw_only=True)
class Settings:
    """A validated project.toml: one typed table per attribute."""

    project: ProjectInfo
    camera: dict[str, Camera]
    stations: Stations
    calibration: Calibration
    adjustment: Adjustment
    design: Design
    tolerance: Tolerance
    fit: FitSettings
    monitoring: Monitoring = dataclasses.field(default_factory=Monitoring)
    conclusions: Conclusions = dataclasses.field(default_factory=Conclusions)
    measure: MeasureSettings = dataclasses.field(default_factory=MeasureSettings)

    def camera_of_station(self, station: str) -> str | None:
        """The camera name of a station ([stations] camera_of, else camera)."""
        return self.stations.camera_of.get(station, self.stations.camera)

    def table_records(self) -> dict[str, dict]:
        """Every table read (all, or those declared to :func:`load_settings`) as JSON-ready values (``camera`` as
        one record per camera, with its derived plate ``format`` and ``sigma_mm``)."""
        declared = [name for name in TABLES if not isinstance(getattr(self, name), UndeclaredTable)]
        out = {name: _record(getattr(self, name)) for name in declared if name != "camera"}
        if "camera" in declared:
            out["camera"] = {name: _record(cam) | {"format": list(cam.format_mm), "sigma_mm": cam.sigma_mm}
                             for name, cam in self.camera.items()}
        return {name: out[name] for name in declared}


def _record(table) -> dict:
    return {f.name: plain_value(getattr(table, f.name)) for f in dataclasses.fields(table)}


def plain_value(value):
    if isinstance(value, tuple):
        return list(value)
    if isinstance(value, dict):
        return dict(value)
    return value


# ---------------------------------------------------------------------------------------------
# validation


def _nearest(name: str, known) -> str:
    match = difflib.get_close_matches(name, list(known), n=1, cutoff=0.0)
    return f" (did you mean '{match[0]}'?)" if match else ""


def _number(value) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)


def _check_range(meta: dict, value, fail):
    low, high = meta["low"], meta["high"]
    too_low = low is not None and (value <= low if meta["low_open"] else value < low)
    too_high = high is not None and (value >= high if meta["high_open"] else value > high)
    if too_low or too_high:
        left = "(" if meta["low_open"] else "["
        right = ")" if meta["high_open"] else "]"
        lo = "-inf" if low is None else f"{low:g}"
        hi = "inf" if high is None else f"{high:g}"
        if low == 0.0 and meta["low_open"] and high is None:
            fail("must be positive")
        fail(f"must lie in {left}{lo}, {hi}{right}")


def _check_value(meta: dict, value, where: str, file: str):
    """The value of one key, converted to its kind, or a PipelineError naming key and value."""
    def fail(msg):
        raise PipelineError(msg, file=file, column=where, value=value)

    kind = meta["kind"]
    choices = meta["choices"]
    if kind == "str":
        if not isinstance(value, str):
            fail("must be a text string")
        if choices and value not in choices:
            fail(f"must be one of {', '.join(choices)}{_nearest(value, choices)}")
        return value
    if kind == "bool":
        if not isinstance(value, bool):
            fail("must be true or false")
        return value
    if kind == "int":
        if not _number(value) or value != int(value):
            fail("must be a whole number")
        _check_range(meta, value, fail)
        return int(value)
    if kind == "float":
        if not _number(value):
            fail("must be a finite number")
        _check_range(meta, value, fail)
        return float(value)
    if kind == "pair":
        if not isinstance(value, list) or len(value) != 2 or not all(_number(v) for v in value):
            fail("must be a list of two finite numbers")
        for v in value:
            _check_range(meta, v, lambda msg: fail(msg.replace("must", "each must")))
        return (float(value[0]), float(value[1]))
    if kind == "date":
        if isinstance(value, datetime.datetime):  # a TOML date-time: the day is what counts (documented)
            return value.date().isoformat()
        if isinstance(value, datetime.date):
            return value.isoformat()
        if isinstance(value, str):
            try:
                return datetime.date.fromisoformat(value).isoformat()
            except ValueError:
                pass
        fail("must be a date, YYYY-MM-DD")
    if kind == "list[str]":
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            fail("must be a list of text strings")
        for v in value:
            if choices and v not in choices:
                fail(f"unknown term '{v}', known: {', '.join(choices)}{_nearest(v, choices)}")
        if len(set(value)) != len(value):
            fail("lists a term twice")
        return tuple(value)
    if kind == "table[str]":
        if not isinstance(value, dict) or not all(isinstance(v, str) for v in value.values()):
            fail("must be a table of text values")
        return dict(value)
    raise AssertionError(kind)


def _table(cls: type, raw: dict, prefix: str, file: str):
    """One table's dataclass from its raw TOML values: unknown and missing keys are errors."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for name in raw:
        if name not in fields:
            raise PipelineError(f"unknown key{_nearest(name, fields)}", file=file, column=f"{prefix}.{name}")
    values = {}
    for name, f in fields.items():
        if name in raw:
            values[name] = _check_value(f.metadata, raw[name], f"{prefix}.{name}", file)
        elif f.metadata.get("required"):
            raise PipelineError("required key is missing", file=file, column=f"{prefix}.{name}")
    return cls(**values)


def _check_camera(name: str, cam: Camera, file: str) -> Camera:
    where = f"camera.{name}"
    if cam.units == "mm" and cam.format is None:
        raise PipelineError("units = \"mm\" needs format = [width, height]", file=file, column=f"{where}.format")
    if cam.units == "px":
        for k in ("pixel_size", "image_size"):
            if getattr(cam, k) is None:
                raise PipelineError(f"units = \"px\" needs {k}", file=file, column=f"{where}.{k}")
        for v in cam.image_size:
            if v != int(v):
                raise PipelineError("must be positive whole pixels", file=file, column=f"{where}.image_size",
                                    value=v)
    diagonal = math.hypot(*cam.format_mm)
    low, high = (share * diagonal / cam.unit_mm for share in SIGMA_SHARE_OF_FORMAT)
    if not low <= cam.sigma <= high:
        raise PipelineError(f"an image sigma must lie between {SIGMA_SHARE_OF_FORMAT[0]:g} and "
                            f"{SIGMA_SHARE_OF_FORMAT[1]:g} of the format's diagonal ({low:.3g} to {high:.3g} "
                            f"{cam.units})", file=file, column=f"{where}.sigma", value=cam.sigma)
    return cam


def _check_cross_keys(settings: Settings, file: str):
    """Checks that involve more than one key."""
    cameras = settings.camera
    stations = settings.stations
    for where, cam_name in [("stations.camera", stations.camera)] + [
            (f"stations.camera_of.{s}", c) for s, c in stations.camera_of.items()]:
        if cam_name is not None and cam_name not in cameras:
            raise PipelineError(f"unknown camera{_nearest(cam_name, cameras)}", file=file, column=where,
                                value=cam_name)
    refs = [k for k in ("azimuth_reference_target", "azimuth_reference_station", "azimuth_reference_bearing")
            if getattr(settings.fit, k) is not None]
    if len(refs) > 1:
        raise PipelineError(f"give one azimuth reference, not {len(refs)}", file=file, column=f"fit.{refs[1]}")
    design = settings.design
    for name in Design.REQUIRED_BY_SHAPE[design.shape]:
        if getattr(design, name) is None:
            raise PipelineError(f"design shape '{design.shape}' needs {name}", file=file, column=f"design.{name}")
    if design.bottom_height is not None and design.top_height is not None \
            and not design.top_height > design.bottom_height:
        raise PipelineError(f"the shell's top must lie above its bottom ({design.bottom_height:g} m)", file=file,
                            column="design.top_height", value=design.top_height)
    if not settings.measure.max_diameter_px > settings.measure.min_diameter_px:
        raise PipelineError(f"must exceed min_diameter_px ({settings.measure.min_diameter_px:g})", file=file,
                            column="measure.max_diameter_px", value=settings.measure.max_diameter_px)
    intervals = settings.conclusions
    if intervals.survey_interval_concern_years > intervals.survey_interval_years:
        raise PipelineError(f"must not exceed survey_interval_years ({intervals.survey_interval_years:g})", file=file,
                            column="conclusions.survey_interval_concern_years",
                            value=intervals.survey_interval_concern_years)


def _read_toml(path: Path) -> dict:
    file = Path(path).name
    try:
        return tomllib.loads(Path(path).read_text(encoding="utf-8-sig"))
    except FileNotFoundError:
        raise PipelineError("required file is missing", file=path) from None
    except IsADirectoryError:
        raise PipelineError("is a folder, not a file", file=path) from None
    except PermissionError:
        raise PipelineError("cannot be read (permission denied)", file=path) from None
    except tomllib.TOMLDecodeError as exc:
        raise PipelineError(f"malformed TOML: {exc}", file=file) from None
    except UnicodeDecodeError as exc:
        raise PipelineError(f"not UTF-8 text: {exc}", file=file) from None


class UndeclaredTable:
    """A table a stage did not declare (its module's ``SETTINGS``): reading it is a bug of the stage, not of the
    project, and raises at once.  Make re-runs a stage only when a table it declares changes (the stage's
    prerequisites are its declared tables), so a stage that read another one would go stale unseen."""

    def __init__(self, name: str):
        self._name = name

    def _refuse(self, *_):
        raise LookupError(f"[{self._name}] of project.toml is read by a stage that does not declare it (add it to "
                          "the stage module's SETTINGS, which Make's prerequisites come from)")

    __getattr__ = __getitem__ = __iter__ = __contains__ = __len__ = _refuse


def load_settings(path: Path, only: tuple[str, ...] | None = None) -> Settings:
    """Read and validate project.toml.

    Parameters
    ----------
    path : the project.toml file
    only : the tables the caller reads (a stage's ``SETTINGS``); every other one is an
        :class:`UndeclaredTable`, which refuses to be read.  None: every table.

    Returns
    -------
    Settings, every key present (its default where the file omits it); with one camera and no
    ``stations.camera``, that camera is every station's.  The whole file is validated whatever ``only`` is.

    Raises
    ------
    PipelineError naming the file, key and value of the first problem.
    """
    file = Path(path).name
    raw = _read_toml(path)
    for table in raw:
        if table not in TABLES:
            raise PipelineError(f"unknown table{_nearest(table, TABLES)}", file=file, column=f"[{table}]")
        if not isinstance(raw[table], dict):
            raise PipelineError("must be a table", file=file, column=table)
    for table in REQUIRED_TABLES:
        if table not in raw:
            raise PipelineError("required table is missing", file=file, column=f"[{table}]")
    if not raw["camera"]:
        raise PipelineError("at least one [camera.<name>] table is needed", file=file, column="[camera]")
    cameras = {}
    for name, table in raw["camera"].items():
        if not isinstance(table, dict):
            raise PipelineError("must be a table [camera.<name>]", file=file, column=f"camera.{name}")
        cameras[name] = _check_camera(name, _table(Camera, table, f"camera.{name}", file), file)
    tables = {name: _table(cls, raw.get(name, {}), name, file) for name, cls in TABLES.items() if name != "camera"}
    if tables["stations"].camera is None and len(cameras) == 1:
        tables["stations"] = dataclasses.replace(tables["stations"], camera=next(iter(cameras)))
    settings = Settings(camera=cameras, **tables)
    _check_cross_keys(settings, file)
    if only is not None:
        if set(only) - set(TABLES):
            raise ValueError(f"no such table of project.toml: {sorted(set(only) - set(TABLES))}")
        settings = dataclasses.replace(settings, **{name: UndeclaredTable(name) for name in TABLES
                                                    if name not in only})
    return settings
