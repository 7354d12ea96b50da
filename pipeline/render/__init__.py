"""The report's figures and the PDF: the only package that imports PyVista/VTK, PIL, Jinja2 and WeasyPrint.

The stage modules (:mod:`pipeline.stages.render`, :mod:`pipeline.stages.report`) read their inputs,
call these functions and write the outputs; nothing here reads or writes a build folder except the
image files a figure function is given a path for.

- :mod:`.plotting`: the off-screen plotter (one theme per plotter, EGL), cropping screenshots; :mod:`.png`: the
  figures' PNG files
- :mod:`.grid`: the gridded deviation field (periodic Delaunay interpolation)
- :mod:`.frame`: the tower frame of the figures (azimuth 0 and its sense)
- :mod:`.maps`, :mod:`.sections`, :mod:`.local`, :mod:`.network`, :mod:`.histograms`: one function per figure
- :mod:`.profiles`: the sections' data (true scale, tower frame), drawn by :mod:`.sections` and written
  by :mod:`.dxf` (``profiles.dxf``); :mod:`.vtu`: the deviation surface for ParaView
- :mod:`.figures`: every figure of the report in order, with its caption
- :mod:`.document`: what the template prints (every verdict and number from ``assess/findings.json``);
  :mod:`.conclusions`: the conclusions section; :mod:`.pdf`: Jinja2 HTML printed by WeasyPrint; :mod:`.listing`:
  a long table as a listing of aligned lines (Appendix A)
- :mod:`.large`: the large-survey threshold (the targets that matter, fields instead of marks) and the
  caps of the PDF's lists

VTK renders off screen through EGL: no X server and no ``DISPLAY``.  The variable must be set
before VTK is first imported, so it is set here, when the package is imported (the figure
modules import PyVista after it).
"""

from __future__ import annotations

import os

os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")  # off screen, no X server
