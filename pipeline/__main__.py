"""Command line: ``python -m pipeline <stage> <project-dir> --build <dir>``.

Only parses arguments, sets up logging and maps a :class:`PipelineError`, or an
error of the file system (an unreadable input, a build path that is a file), to
one line on stderr and exit status 2.  Each stage's work is its module's ``main``.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from pathlib import Path

from .errors import PipelineError
from .runtime import no_huge_pages

# stage name -> module implementing main(project_dir, build_dir)
STAGES = {
    "measure": "pipeline.stages.measure",
    "import": "pipeline.stages.import_",
    "triangulate": "pipeline.stages.triangulate",
    "calibrate": "pipeline.stages.calibrate",
    "fit": "pipeline.stages.fit",
    "compare": "pipeline.stages.compare",
    "assess": "pipeline.stages.assess",
    "render": "pipeline.stages.render",
    "report": "pipeline.stages.report",
    "imperfections": "pipeline.stages.imperfections",  # main(project_dir, build_dir, nodes_csv, ...)
}


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m pipeline",
                                     description="tower-inspect: cooling-tower photogrammetry pipeline")
    sub = parser.add_subparsers(dest="command", required=True)
    for stage in STAGES:
        p = sub.add_parser(stage, help=f"run the {stage} stage")
        p.add_argument("project_dir", type=Path, help="project folder (project.toml, observations.csv, ...)")
        p.add_argument("--build", type=Path, required=True, help="build folder for this project's outputs")
        p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
        if stage == "imperfections":
            p.add_argument("--nodes", type=Path, required=True, help="CSV of node, X, Y, Z (m, tower frame)")
            p.add_argument("--max-offset", type=float, default=1.0, help="m from the best-fit surface beyond which "
                           "a node is off the shell (default 1)")
            p.add_argument("--field", choices=("best-fit", "design"), default="best-fit",
                           help="the deviation exported (default best-fit)")
    sub.add_parser("keys", help="print the project.toml key reference (Markdown)")
    split = sub.add_parser("settings", help="validate project.toml and write one JSON file per table (for Make)")
    split.add_argument("project_dir", type=Path, help="project folder")
    split.add_argument("--out", type=Path, required=True, help="folder for <table>.json")
    deps = sub.add_parser("code-deps", help="write the Make fragment of the code each stage runs (its imports)")
    deps.add_argument("--out", type=Path, required=True, help="the fragment to write (rewritten only when it changes)")
    sim = sub.add_parser("simulate", help="write a simulated sample project")
    sim.add_argument("scenario", help="scenario name (cet-iasi, cet-iasi-1985, cet-iasi-photos)")
    sim.add_argument("out", type=Path, help="project folder to write")
    photos = sub.add_parser("photographs", help="render the photographs of a simulated project of photographs "
                            "(its truth/render.json) into its images/")
    photos.add_argument("project_dir", type=Path, help="project folder")
    return parser


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    no_huge_pages()
    logging.basicConfig(level=logging.DEBUG if getattr(args, "verbose", False) else logging.INFO,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s", stream=sys.stderr)
    try:
        if args.command == "keys":
            from .io.keys import schema_as_markdown
            print(schema_as_markdown())
            return 0
        if args.command == "settings":
            from .io.epochs import epoch_chain, previous_make_fragment
            from .io.settings import load_settings
            from .io.settings_records import write_table_records
            from .io.files import replace_if_changed
            settings = load_settings(args.project_dir / "project.toml")
            epoch_chain(args.project_dir)  # before any make runs (a cycle would recurse without end) and any file
            write_table_records(settings, args.out)
            replace_if_changed(args.out / "previous.mk",
                               previous_make_fragment(args.project_dir, args.out.resolve().parent).encode())
            return 0
        if args.command == "code-deps":
            from .codedeps import make_fragment
            from .io.files import replace_if_changed
            args.out.parent.mkdir(parents=True, exist_ok=True)
            replace_if_changed(args.out, make_fragment(STAGES).encode())
            os.utime(args.out)  # checked now: the Makefile runs this again only when a module is newer
            return 0
        if args.command == "simulate":
            if args.scenario == "cet-iasi-photos":
                from .simulate_photographs import write_photographs_project
                write_photographs_project(args.out)
                return 0
            from . import simulate
            simulate.write_scenario(args.scenario, args.out)
            return 0
        if args.command == "photographs":
            from .simulate_photographs import render_photographs
            render_photographs(args.project_dir)
            return 0
        extra = ({"nodes_csv": args.nodes, "max_offset_m": args.max_offset, "field": args.field}
                 if args.command == "imperfections" else {})
        importlib.import_module(STAGES[args.command]).main(args.project_dir, args.build, **extra)
        return 0
    except PipelineError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # the file system: an unreadable input, a build path that is a file or read-only
        where = exc.filename if exc.filename is not None else "?"
        if isinstance(exc, (FileExistsError, NotADirectoryError)):
            print(f"error: {where}: is a file where a folder is needed (check the build path)", file=sys.stderr)
        else:
            print(f"error: {where}: {exc.strerror or exc} (check the path and its permissions)", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
