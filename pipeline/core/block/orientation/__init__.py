"""Automatic initial values for a block: no station positions and no control needed.

From the nominal interior orientation of each camera:

1. the relative orientation of a well-conditioned pair of stations: the
   essential matrix from normalised image coordinates (eight-point algorithm
   inside RANSAC), the one of its four decompositions that puts the points in
   front of both cameras, and the triangulation of their common points;
2. every further station by resection on the points already known (linear DLT
   on six or more points inside RANSAC, the pose refined by Gauss-Newton), in
   the order of most known points first, each followed by the triangulation of
   the points that now have two well-intersecting rays;
3. scale from the known distances, or the frame of the control points (a
   similarity) when at least three are given.

A survey measured from its photographs brings each photograph's approximate pose (the measure stage's
resection on the targets' layout): :func:`initial_values_from_poses` takes those instead of steps 1 and 2.

Internally the camera frame is the computer-vision one (x right, y down, z
forward: ``p = R (X - C)``), so normalised coordinates are ``u = (x - xp)/c``,
``v = -(y - yp)/c``; the rotation T of eq. 2.1 is ``[-R0; R1; -R2]``.

Modules: :mod:`.relative` (essential matrix, relative orientation of a pair),
:mod:`.resection` (a station from known points: DLT, P3P, pose refinement; ray
intersection), :mod:`.network` (the whole block grown from the best pair).
"""

from .network import InitialValues, initial_values, initial_values_from_poses, rotation_T

__all__ = ["InitialValues", "initial_values", "initial_values_from_poses", "rotation_T"]
