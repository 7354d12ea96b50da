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


class StageFolder:
    """The output folder of one stage; ``target`` is the file Make builds it by (published last)."""

    stage = ""
    target = ""

    def __init__(self, folder: Path):
        self.folder = Path(folder)

    def file(self, name: str) -> Path:
        return self.folder / name

    @property
    def summary(self) -> Path:
        return self.folder / "summary.json"

    def require(self) -> "StageFolder":
        """This folder, or a PipelineError saying which stage to run first."""
        need = self.folder / self.target
        if not need.is_file():
            raise PipelineError(f"the {self.stage} stage has not run (make {self.stage})", file=need)
        return self


class ImportFolder(StageFolder):
    stage, target = "import", "observations.parquet"
    TABLES = ("stations", "cameras", "points", "distances", "control", "observations")

    def table(self, name: str) -> Path:
        """``<name>.parquet`` of :data:`TABLES`."""
        return self.folder / f"{name}.parquet"

    @property
    def observations(self) -> Path:
        return self.table("observations")

    @property
    def project(self) -> Path:
        """The resolved settings, defaults filled in (for the record; stages read project.toml)."""
        return self.folder / "project.json"


class BlockFolder(StageFolder):
    """An adjusted block: the triangulate or the calibrate stage (the same tables)."""

    target = "points.parquet"
    TABLES = ("stations", "station_covariance", "residuals", "points")

    def __init__(self, folder: Path, stage: str):
        super().__init__(folder)
        self.stage = stage

    def table(self, name: str) -> Path:
        return self.folder / f"{name}.parquet"

    @property
    def points(self) -> Path:
        return self.table("points")

    @property
    def stations(self) -> Path:
        return self.table("stations")

    @property
    def station_covariance(self) -> Path:
        return self.table("station_covariance")

    @property
    def residuals(self) -> Path:
        return self.table("residuals")


class FitFolder(StageFolder):
    stage, target = "fit", "deviations.parquet"

    @property
    def shape(self) -> Path:
        return self.folder / "shape.json"

    @property
    def deviations(self) -> Path:
        return self.folder / "deviations.parquet"


class RenderFolder(StageFolder):
    stage, target = "render", "figures.json"

    @property
    def figures(self) -> Path:
        return self.folder / "figures.json"

    @property
    def stats(self) -> Path:
        return self.folder / "stats.json"

    @property
    def deviation_grid(self) -> Path:
        return self.folder / "deviation_grid.csv"


class ReportFolder(StageFolder):
    """The report stage writes into the build folder itself."""

    stage, target = "report", "report.pdf"

    @property
    def pdf(self) -> Path:
        return self.folder / "report.pdf"

    @property
    def targets_csv(self) -> Path:
        return self.folder / "targets.csv"

    @property
    def deviation_grid_csv(self) -> Path:
        return self.folder / "deviation_grid.csv"


class BuildPaths:
    """The build folder of one project: ``import``, ``triangulate``, ``calibrate``, ``fit``, ``render``,
    ``report`` (the folder itself) and ``settings`` (one JSON file per project.toml table)."""

    def __init__(self, build_dir: Path):
        self.root = Path(build_dir)
        self.import_ = ImportFolder(self.root / "import")
        self.triangulate = BlockFolder(self.root / "triangulate", "triangulate")
        self.calibrate = BlockFolder(self.root / "calibrate", "calibrate")
        self.fit = FitFolder(self.root / "fit")
        self.render = RenderFolder(self.root / "render")
        self.report = ReportFolder(self.root)
        self.settings = self.root / "settings"

    def block(self, stage: str) -> BlockFolder:
        """The adjusted-block folder of ``stage`` ("triangulate" or "calibrate")."""
        return {"triangulate": self.triangulate, "calibrate": self.calibrate}[stage]
