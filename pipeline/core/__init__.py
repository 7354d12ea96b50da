"""The numerics of the method, without I/O: arrays in, arrays out, lengths in m (plate coordinates in mm).

One folder per part of Barbalata (1980):

- :mod:`.camera`: one photograph: the camera geometry (eq. 2.1) and the lens distortion (eq. 3.1)
- :mod:`.measure`: the photographs (before the paper's image coordinates): targets detected, their sub-pixel
  centres (an ellipse through edge points), identified from a few seeds, corrected for the perspective
  eccentricity; and a renderer of photographs with known truth for testing it
- :mod:`.block`: the photogrammetric block (sections 2 and 3, PROIECT5 and ETALON): the DLT (eq. 2.2) and its
  constraints (eq. 2.4, 2.5), the normal equations reduced over 3x3 point blocks (eq. 2.11, 2.12, 3.6-3.8), the
  self-calibrating model (eq. 3.1-3.12), the datum (eq. 3.3, inner constraints), the blunder test in rounds, the
  initial values from the images alone, forward intersection
- :mod:`.shell`: the shell (section 4, CONFORM): the best-fitting hyperboloid of revolution by Gauss-Helmert
  (eq. 4.6-4.13), the deviations (eq. 4.14), the reference outside the zones of deformation, the precision of
  every derived quantity with the errors the targets share, the tower frame and the lean, local imperfections,
  the deviation field
- :mod:`.epochs`: two surveys of one tower (beyond the paper): the congruence test and the movement of each target

Beside them :mod:`.convergence` (convergence as a value), :mod:`.covariance` (propagation ``J C J'``) and
:mod:`.compiled` (the options of every numba kernel), which every part uses.  A module imports only from its own
folder, the folders above it in this list and the three beside (camera: none; measure: camera; block: camera;
shell: camera; epochs: camera, shell); ``tests/test_layout.py`` holds it to that.
"""
