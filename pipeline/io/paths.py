"""Every file of a build folder, named once.

:class:`BuildPaths` owns the layout of ``<build>/`` (``../shared/CONTRACT.md``):
one attribute per stage folder, one property per artifact.  A stage asks for the
outputs of the stage before it through :meth:`StageFolder.require`, which is the
one place that says "the X stage has not run".  The Makefile names the same
files (its ``*_OUT`` targets are the ``target`` of each folder).
"""

from __future__ import annotations

from pathlib import Path

from ..errors import PipelineError


def folder_file(name: str) -> property:
    """A property giving ``<folder>/<name>``: one line per artifact."""
    return property(lambda self: self.folder / name, doc=f"``{name}`` in this stage's folder")


class StageFolder:
    """The output folder of one stage; ``target`` is the file Make builds it by (published last)."""

    stage = ""
    target = ""

    def __init__(self, folder: Path):
        self.folder = Path(folder)

    def file(self, name: str) -> Path:
        return self.folder / name

    summary = folder_file("summary.json")

    def require(self) -> "StageFolder":
        """This folder, or a PipelineError saying which stage to run first."""
        need = self.folder / self.target
        if not need.is_file():
            raise PipelineError(f"the {self.stage} stage has not run (make {self.stage})", file=need)
        return self


class ImportFolder(StageFolder):
    """The validated measurements and the project's tables (plate mm, m)."""

    stage, target = "import", "observations.parquet"
    TABLES = ("stations", "cameras", "points", "distances", "control", "observations")

    def table(self, name: str) -> Path:
        """``<name>.parquet``, one of :data:`TABLES`."""
        return self.folder / f"{name}.parquet"

    observations = folder_file("observations.parquet")

    project = folder_file("project.json")  # the settings the import read, resolved (for the record)


class BlockFolder(StageFolder):
    """An adjusted block: the triangulate or the calibrate stage (the same tables)."""

    target = "points.parquet"
    TABLES = ("stations", "station_covariance", "residuals", "points")
    COVARIANCE_TABLES = ("shape_modes", "datum_modes")  # calibrate only: what the targets' errors share

    def __init__(self, folder: Path, stage: str):
        super().__init__(folder)
        self.stage = stage

    def table(self, name: str) -> Path:
        """``<name>.parquet``, one of :data:`TABLES`."""
        return self.folder / f"{name}.parquet"

    points = folder_file("points.parquet")
    stations = folder_file("stations.parquet")
    station_covariance = folder_file("station_covariance.parquet")
    residuals = folder_file("residuals.parquet")
    shape_modes = folder_file("shape_modes.parquet")  # calibrate only
    datum_modes = folder_file("datum_modes.parquet")  # calibrate only


def stage_folder(name: str, stage: str, target: str, doc: str, **files: str) -> type:
    """A :class:`StageFolder` class with one property per file (``attribute = file name``)."""
    namespace = {"__doc__": doc, "stage": stage, "target": target}
    namespace |= {attr: folder_file(file) for attr, file in files.items()}
    return type(name, (StageFolder,), namespace)


MeasureFolder = stage_folder("MeasureFolder", "measure", "observations.csv",
                             "The image coordinates measured in the photographs (CONTRACT.md, \"Photographs\").",
                             observations="observations.csv", detections="detections.parquet",
                             orientations="orientations.parquet")
FitFolder = stage_folder("FitFolder", "fit", "deviations.parquet",
                         "The best-fit hyperboloid and every target's deviation (CONTRACT.md).",
                         shape="shape.json", deviations="deviations.parquet", local="local.parquet",
                         neighbours="neighbours.parquet")
CompareFolder = stage_folder("CompareFolder", "compare", "displacements.parquet",
                             "This epoch against the previous one: displacements and the tests (CONTRACT.md).",
                             displacements="displacements.parquet", summary="summary.json",
                             history="history.parquet")
AssessFolder = stage_folder("AssessFolder", "assess", "findings.json",
                            "Every judgement of the survey: findings.json, and the targets of each zone of concern.",
                            findings="findings.json", zones="zones.parquet")
RenderFolder = stage_folder("RenderFolder", "render", "figures.json",
                            "The report's figures (PNG, listed in figures.json), the gridded deviations.",
                            figures="figures.json",
                            deviation_grid="deviation_grid.csv", deviation_surface="deviation_surface.vtu",
                            profiles_dxf="profiles.dxf")
ReportFolder = stage_folder("ReportFolder", "report", "report.pdf",
                            "The report stage writes into the build folder itself.", pdf="report.pdf",
                            targets_csv="targets.csv", displacements_csv="displacements.csv",
                            deviation_grid_csv="deviation_grid.csv",
                            deviation_surface_vtu="deviation_surface.vtu", profiles_dxf="profiles.dxf")
ImperfectionsFolder = stage_folder("ImperfectionsFolder", "imperfections", "summary.json",
                                   "The deviation field at an FE model's nodes (make imperfections NODES=...).",
                                   nodes="nodes.csv", inp="imperfection.inp", summary="summary.json")


class BuildPaths:
    """The build folder of one project: ``measure``, ``import``, ``triangulate``, ``calibrate``, ``fit``, ``compare``,
    ``assess``, ``render``,
    ``report`` (the folder itself) and ``settings`` (one JSON file per project.toml table)."""

    def __init__(self, build_dir: Path):
        self.root = Path(build_dir)
        self.measure = MeasureFolder(self.root / "measure")
        self.import_ = ImportFolder(self.root / "import")
        self.triangulate = BlockFolder(self.root / "triangulate", "triangulate")
        self.calibrate = BlockFolder(self.root / "calibrate", "calibrate")
        self.fit = FitFolder(self.root / "fit")
        self.compare = CompareFolder(self.root / "compare")
        self.assess = AssessFolder(self.root / "assess")
        self.render = RenderFolder(self.root / "render")
        self.report = ReportFolder(self.root)
        self.imperfections = ImperfectionsFolder(self.root / "imperfections")
        self.settings = self.root / "settings"

    def block(self, stage: str) -> BlockFolder:
        """The adjusted-block folder of ``stage`` ("triangulate" or "calibrate")."""
        return {"triangulate": self.triangulate, "calibrate": self.calibrate}[stage]
