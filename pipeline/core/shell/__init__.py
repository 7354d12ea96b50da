"""The shell: section 4 of the paper (CONFORM), and what the engineer needs of it beyond.

- :mod:`.hyperboloid`: the hyperboloid of revolution (eq. 4.6, seven parameters), its Gauss-Helmert adjustment
  weighted by every target's covariance (eq. 4.8-4.13), the orthogonal distance of a point (eq. 4.14);
  :mod:`.fit_kernels`: its compiled loops
- :mod:`.fit`: the robust fit (targets off the shell excluded) and every target's deviations, from the best fit
  and from the design (:mod:`.design`: the design meridian)
- :mod:`.reference`: the reference surface fitted outside the zones of deformation, so that they cannot pull it;
  :mod:`.zones`: the neighbours on the shell, the isolated-target test, the zones and their tests
- :mod:`.correlated`: the targets' covariance with what they share (scale, datum, the network's modes) and its
  propagation; :mod:`.precision`: the sigma of every derived quantity with it
- :mod:`.frame`: the tower frame (azimuths, the lean of the axis, ring-by-ring circles); :mod:`.local`: local
  imperfections over a gauge (eq. L.1); :mod:`.field`: the deviation field at any point of the shell
"""
