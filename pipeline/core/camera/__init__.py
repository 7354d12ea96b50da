"""One photograph and its camera: the geometry of the bundle (eq. 2.1: the rotation T, the projection centre,
the interior orientation c, xp, yp; similarity transforms) in :mod:`.geometry`, and the lens distortion of
eq. 3.1 (K1, K2, K3, P1, P2) in :mod:`.distortion`, the one implementation.
"""
