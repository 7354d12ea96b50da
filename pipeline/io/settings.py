"""project.toml: the one table of known keys, their types, defaults and meaning.

The table ``SCHEMA`` drives validation (unknown keys are errors that name the
nearest known key) and the README's reference of keys
(``python -m pipeline keys`` prints it).  Camera tables (``[camera.<name>]``)
share one sub-schema.  A project's file holds only its overrides.
"""

from __future__ import annotations

import dataclasses
import datetime
import difflib
import math
import tomllib
from pathlib import Path
from typing import Any

from ..errors import PipelineError
from ..core.geometry import DISTORTION_TERMS


@dataclasses.dataclass(frozen=True)
class Key:
    """One key of project.toml."""

    name: str
    kind: str  # "str", "float", "int", "bool", "date", "pair", "list[str]", "table[str]"
    default: Any
    unit: str
    description: str
    choices: tuple = ()
    required: bool = False


CAMERA_KEYS = (
    Key("units", "str", None, "", "coordinate units of observations.csv for this camera",
        choices=("mm", "px"), required=True),
    Key("principal_distance", "float", None, "mm", "c, nominal or precalibrated", required=True),
    Key("principal_point", "pair", (0.0, 0.0), "mm", "xp, yp from the plate centre, x right, y up"),
    Key("format", "pair", None, "mm", "plate width, height (units = \"mm\")"),
    Key("pixel_size", "float", None, "mm", "pixel pitch (units = \"px\")"),
    Key("image_size", "pair", None, "px", "image width, height (units = \"px\")"),
    Key("sigma", "float", None, "units", "a-priori standard deviation of one image coordinate",
        required=True),
    Key("sigma_principal_distance", "float", None, "mm",
        "a-priori sigma of c for the calibrate stage (default: c free)"),
    Key("sigma_principal_point", "float", None, "mm",
        "a-priori sigma of xp and yp for the calibrate stage (default: free)"),
) + tuple(
    Key(term, "float", 0.0, unit, f"a-priori value of {term} (eq. 3.1); held at it when not estimated")
    for term, unit in zip(DISTORTION_TERMS, ("mm^-2", "mm^-4", "mm^-6", "mm^-1", "mm^-1"))
) + tuple(
    Key(f"sigma_{term}", "float", None, unit, f"a-priori sigma of {term} (default: free when estimated)")
    for term, unit in zip(DISTORTION_TERMS, ("mm^-2", "mm^-4", "mm^-6", "mm^-1", "mm^-1"))
)

SCHEMA: dict[str, tuple[Key, ...]] = {
    "project": (
        Key("name", "str", None, "", "shown on the report", required=True),
        Key("site", "str", "", "", "plant and location"),
        Key("epoch", "date", None, "", "date of the photography, ISO 8601", required=True),
        Key("tower", "str", "", "", "tower identifier at the site"),
        Key("simulated", "bool", False, "", "true for a simulated survey (stated on the report)"),
        Key("description", "str", "", "", "free text: method, conditions, weather, operating state"),
    ),
    "stations": (
        Key("camera", "str", None, "", "camera of every station not listed in camera_of"),
        Key("camera_of", "table[str]", {}, "", "per-station camera: station = camera name"),
    ),
    "calibration": (
        Key("interior", "str", "per-station", "", "interior orientation per photograph or per camera",
            choices=("per-station", "per-camera")),
        Key("distortion", "list[str]", list(DISTORTION_TERMS), "", "terms of eq. 3.1 to estimate",
            choices=DISTORTION_TERMS),
        Key("correlation_limit", "float", 0.98, "",
            "warn when two calibration parameters correlate beyond this (not separable by the network)"),
    ),
    "adjustment": (
        Key("constraint_weight", "float", 1e8, "",
            "k of eq. 2.10: weight of each DLT constraint relative to one image coordinate"),
        Key("max_iterations", "int", 30, "", "Gauss-Newton iterations at most, per adjustment"),
        Key("reject_blunders", "bool", True, "", "data snooping: reject gross errors in rounds"),
        Key("alpha", "float", 0.001, "", "significance level of the blunder test, per image point"),
    ),
    "design": (
        Key("shape", "str", None, "", "design meridian", choices=("hyperboloid", "two-hyperbolas",
                                                                  "meridian-table")),
        Key("throat_radius", "float", None, "m", "radius at the throat"),
        Key("c", "float", None, "m", "imaginary semi-axis of the hyperboloid (shape = hyperboloid)"),
        Key("c_lower", "float", None, "m", "c below the throat (shape = two-hyperbolas)"),
        Key("c_upper", "float", None, "m", "c above the throat (shape = two-hyperbolas)"),
        Key("meridian_table", "str", None, "", "CSV of height_m, radius_m (shape = meridian-table)"),
        Key("throat_height", "float", None, "m", "height of the throat above the base"),
        Key("bottom_height", "float", None, "m", "height of the shell's lower edge above the base"),
        Key("top_height", "float", None, "m", "height of the shell's upper edge above the base"),
        Key("wall_thickness", "float", None, "m", "design wall thickness of the shell (mid-shell)"),
    ),
    "tolerance": (
        Key("deviation_mm", "float", None, "mm",
            "allowed deviation from design; default: the smaller of half the wall thickness and 100 mm"),
        Key("source", "str", "", "", "where the tolerance comes from (printed on the report)"),
    ),
    "fit": (
        Key("azimuth_reference_target", "str", None, "", "target whose direction from the axis is azimuth 0"),
        Key("azimuth_reference_station", "str", None, "", "station whose direction from the axis is azimuth 0"),
        Key("azimuth_reference_bearing", "float", None, "deg", "azimuth 0 as a bearing in the object frame"),
        Key("azimuth_sense", "str", "clockwise", "", "sense of increasing azimuth, seen from above",
            choices=("clockwise", "anticlockwise")),
        Key("outlier_k", "float", 5.0, "",
            "points off the shell, excluded from the fit: deviation from the median beyond k x 1.4826 x MAD and 3 sigma"),
    ),
}

REQUIRED_TABLES = ("project", "camera", "stations")


def _nearest(name: str, known) -> str:
    match = difflib.get_close_matches(name, list(known), n=1, cutoff=0.0)
    return f" (did you mean '{match[0]}'?)" if match else ""


def _check_value(key: Key, value, where: str, file: str):
    def fail(msg):
        raise PipelineError(msg, file=file, column=where, value=value)

    kind = key.kind
    if kind == "str":
        if not isinstance(value, str):
            fail("must be a text string")
        if key.choices and value not in key.choices:
            fail(f"must be one of {', '.join(key.choices)}{_nearest(value, key.choices)}")
        return value
    if kind == "bool":
        if not isinstance(value, bool):
            fail("must be true or false")
        return value
    if kind in ("float", "int"):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            fail("must be a finite number")
        return float(value) if kind == "float" else int(value)
    if kind == "pair":
        if (not isinstance(value, list) or len(value) != 2
                or any(isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)
                       for v in value)):
            fail("must be a list of two finite numbers")
        return (float(value[0]), float(value[1]))
    if kind == "date":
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
            if key.choices and v not in key.choices:
                fail(f"unknown term '{v}', known: {', '.join(key.choices)}{_nearest(v, key.choices)}")
        if len(set(value)) != len(value):
            fail("lists a term twice")
        return list(value)
    if kind == "table[str]":
        if not isinstance(value, dict) or not all(isinstance(v, str) for v in value.values()):
            fail("must be a table of text values")
        return dict(value)
    raise AssertionError(kind)


def _check_table(raw: dict, keys: tuple[Key, ...], prefix: str, file: str) -> dict:
    known = {k.name: k for k in keys}
    for name in raw:
        if name not in known:
            raise PipelineError(f"unknown key{_nearest(name, known)}", file=file, column=f"{prefix}.{name}")
    out = {}
    for key in keys:
        if key.name in raw:
            out[key.name] = _check_value(key, raw[key.name], f"{prefix}.{key.name}", file)
        elif key.required:
            raise PipelineError("required key is missing", file=file, column=f"{prefix}.{key.name}")
        else:
            out[key.name] = key.default
    return out


def _check_camera(name: str, cam: dict, file: str) -> dict:
    where = f"camera.{name}"
    if cam["units"] == "mm":
        if cam["format"] is None:
            raise PipelineError("units = \"mm\" needs format = [width, height]", file=file,
                                column=f"{where}.format")
        for v in cam["format"]:
            if v <= 0:
                raise PipelineError("format must be positive", file=file, column=f"{where}.format", value=v)
    else:
        for k in ("pixel_size", "image_size"):
            if cam[k] is None:
                raise PipelineError(f"units = \"px\" needs {k}", file=file, column=f"{where}.{k}")
        if cam["pixel_size"] <= 0:
            raise PipelineError("must be positive", file=file, column=f"{where}.pixel_size",
                                value=cam["pixel_size"])
        for v in cam["image_size"]:
            if v <= 0 or v != int(v):
                raise PipelineError("must be positive whole pixels", file=file,
                                    column=f"{where}.image_size", value=v)
        cam["format"] = (cam["image_size"][0] * cam["pixel_size"], cam["image_size"][1] * cam["pixel_size"])
    if cam["principal_distance"] <= 0:
        raise PipelineError("must be positive", file=file, column=f"{where}.principal_distance",
                            value=cam["principal_distance"])
    if cam["sigma"] <= 0:
        raise PipelineError("must be positive", file=file, column=f"{where}.sigma", value=cam["sigma"])
    for k in ("sigma_principal_distance", "sigma_principal_point") + tuple(f"sigma_{t}" for t in DISTORTION_TERMS):
        if cam[k] is not None and not cam[k] > 0:
            raise PipelineError("must be positive (omit the key to leave the parameter free)", file=file,
                                column=f"{where}.{k}", value=cam[k])
    scale = 1.0 if cam["units"] == "mm" else cam["pixel_size"]
    cam["sigma_mm"] = cam["sigma"] * scale
    return cam


def load_project(path: Path) -> dict:
    """Read and validate project.toml; return the resolved configuration.

    Every known key is present in the result, with its default where the file
    omits it.  Camera tables gain ``format`` (mm, derived for pixel cameras)
    and ``sigma_mm``.

    Raises
    ------
    PipelineError naming the file, key and value of the first problem.
    """
    file = Path(path).name
    try:
        raw = tomllib.loads(Path(path).read_text(encoding="utf-8-sig"))
    except FileNotFoundError:
        raise PipelineError("required file is missing", file=path) from None
    except tomllib.TOMLDecodeError as exc:
        raise PipelineError(f"malformed TOML: {exc}", file=file) from None
    except UnicodeDecodeError as exc:
        raise PipelineError(f"not UTF-8 text: {exc}", file=file) from None

    known_tables = set(SCHEMA) | {"camera"}
    for table in raw:
        if table not in known_tables:
            raise PipelineError(f"unknown table{_nearest(table, known_tables)}", file=file, column=f"[{table}]")
        if not isinstance(raw[table], dict):
            raise PipelineError("must be a table", file=file, column=table)
    for table in REQUIRED_TABLES:
        if table not in raw:
            raise PipelineError("required table is missing", file=file, column=f"[{table}]")

    config = {name: _check_table(raw.get(name, {}), keys, name, file) for name, keys in SCHEMA.items()}
    cameras = {}
    if not raw["camera"]:
        raise PipelineError("at least one [camera.<name>] table is needed", file=file, column="[camera]")
    for name, table in raw["camera"].items():
        if not isinstance(table, dict):
            raise PipelineError("must be a table [camera.<name>]", file=file, column=f"camera.{name}")
        cameras[name] = _check_camera(name, _check_table(table, CAMERA_KEYS, f"camera.{name}", file), file)
    config["camera"] = cameras

    stations = config["stations"]
    if stations["camera"] is None and len(cameras) == 1:
        stations["camera"] = next(iter(cameras))
    for where, cam_name in [("stations.camera", stations["camera"])] + [
            (f"stations.camera_of.{s}", c) for s, c in stations["camera_of"].items()]:
        if cam_name is not None and cam_name not in cameras:
            raise PipelineError(f"unknown camera{_nearest(cam_name, cameras)}", file=file, column=where,
                                value=cam_name)
    refs = [k for k in ("azimuth_reference_target", "azimuth_reference_station", "azimuth_reference_bearing")
            if config["fit"][k] is not None]
    if len(refs) > 1:
        raise PipelineError(f"give one azimuth reference, not {len(refs)}", file=file, column=f"fit.{refs[1]}")
    return config


def schema_as_markdown() -> str:
    """The key reference as a Markdown table (for the README)."""
    rows = ["| key | type | default | unit | meaning |", "| --- | --- | --- | --- | --- |"]
    tables = list(SCHEMA.items())
    tables.insert(1, ("camera.<name>", CAMERA_KEYS))
    for table, keys in tables:
        for k in keys:
            default = "required" if k.required else ("" if k.default is None else repr(k.default))
            choices = f" ({' / '.join(k.choices)})" if k.choices else ""
            rows.append(f"| `{table}.{k.name}` | {k.kind} | {default} | {k.unit} | {k.description}{choices} |")
    return "\n".join(rows)
