"""The report is reproducible (the same PDF bytes from the same inputs, in any build folder), is
published all or none, and each stage removes the temporaries a killed run of it left behind."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import time
import zlib

import pytest

from conftest import SAMPLE_GROUP, SOURCE_DATE_EPOCH
from pipeline.io import files, tables
from pipeline.stages import report

# with the other readers of the session's sample build, on one worker (conftest.py)
pytestmark = pytest.mark.xdist_group(SAMPLE_GROUP)


def pdf_text_bytes(data: bytes) -> bytes:
    """The PDF with its Flate streams inflated (what a grep of the compressed file would miss)."""
    parts = [data]
    for m in re.finditer(rb"stream\r?\n", data):
        try:
            parts.append(zlib.decompressobj().decompress(data[m.end():data.find(b"endstream", m.end())]))
        except zlib.error:
            pass
    return b"".join(parts)


def dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_the_pdf_is_byte_identical_in_two_build_folders(sample_build, tmp_path, monkeypatch):
    """The session's sample report (a child process, its own build folder, some minutes ago) and the report
    stage run again here, in this process, into a copy of that build folder under another name: the same
    bytes, and neither build folder's path in the PDF."""
    monkeypatch.setenv("SOURCE_DATE_EPOCH", SOURCE_DATE_EPOCH)  # as the sample build's (conftest.ENV)
    first, second = sample_build.build, tmp_path / "another-build-folder"
    shutil.copytree(first, second)
    (second / "report.pdf").unlink()
    report.main(sample_build.project, second)
    one, two = (first / "report.pdf").read_bytes(), (second / "report.pdf").read_bytes()
    assert one == two
    for build in (first, second):
        assert str(build).encode() not in pdf_text_bytes(one)
    text = subprocess.run(["pdftotext", str(second / "report.pdf"), "-"], capture_output=True, check=True).stdout
    assert b"2023-11-14 22:13 UTC" in text  # SOURCE_DATE_EPOCH
    assert (first / "targets.csv").read_bytes() == (second / "targets.csv").read_bytes()
    assert not list(second.glob(".*.tmp-*"))


def test_stale_temporaries_of_a_dead_writer_are_removed(tmp_path):
    dead, live = dead_pid(), os.getpid()
    out = tmp_path / "render"
    stale_dir = tmp_path / f".render.tmp-{dead}-abc"
    live_dir = tmp_path / f".render.tmp-{live}-def"
    other_stage = tmp_path / f".calibrate.tmp-{dead}-ghi"
    old_unnamed = tmp_path / ".render.tmp-k2j4x9"  # from before the pid was in the name
    for d in (stale_dir, live_dir, other_stage, old_unnamed):
        d.mkdir()
        (d / "part.parquet").write_bytes(b"x")
    old = time.time() - files.STALE_AFTER_S - 60
    os.utime(old_unnamed, (old, old))
    with tables.StageOutputs(out, {}, last="summary.json") as outputs:
        assert outputs.scratch.name.startswith(f".render.tmp-{live}-")
        outputs.json("summary.json", {"ok": True})
    assert not stale_dir.exists() and not old_unnamed.exists()
    assert live_dir.exists() and other_stage.exists()  # a live run's, another stage's: kept
    assert (out / "summary.json").is_file()

    pdf = tmp_path / "report.pdf"
    stale_file, live_file = tmp_path / f".report.pdf.tmp-{dead}-x1", tmp_path / f".report.pdf.tmp-{live}-x2"
    other_file = tmp_path / f".targets.csv.tmp-{dead}-x3"
    for f in (stale_file, live_file, other_file):
        f.write_bytes(b"partial")
    files.write_atomically(pdf, b"%PDF")
    assert pdf.read_bytes() == b"%PDF"
    assert not stale_file.exists() and live_file.exists() and other_file.exists()


def test_the_report_files_are_published_all_or_none(tmp_path):
    first, last = tmp_path / "targets.csv", tmp_path / "report.pdf"
    with pytest.raises(TypeError):
        files.write_all_atomically({first: b"a,b\n", tmp_path / "deviation_grid.csv": "not bytes", last: b"%PDF"})
    assert not first.exists() and not last.exists()
    assert not list(tmp_path.glob(".*.tmp-*"))
    files.write_all_atomically({first: b"a,b\n", last: b"%PDF"})
    assert first.read_bytes() == b"a,b\n" and last.read_bytes() == b"%PDF"
    assert last.stat().st_mtime_ns >= first.stat().st_mtime_ns  # the Make target last
