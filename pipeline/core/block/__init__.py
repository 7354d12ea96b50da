"""The photogrammetric block: sections 2 (PROIECT5) and 3 (ETALON) of the paper.

- :mod:`.dlt`: the observation model, eq. 2.2 (eleven projective parameters per photograph), and its five
  constraints, eq. 2.4, 2.5, as heavily weighted observations (eq. 2.10)
- :mod:`.selfcal`: the self-calibrating model, eq. 3.1 (shared distortion) with the two constraints F1, F2 per
  photograph or one interior orientation per camera, a-priori values as observations (eq. 3.3);
  :mod:`.calibration`: its setup, starting values and the interior and exterior orientation recovered
  (eq. 3.10-3.12)
- :mod:`.normals`: the normal equations reduced over the 3x3 point blocks (eq. 2.11, 2.12; 3.6-3.8), the Schur
  complement; :mod:`.kernels`: its compiled loops; :mod:`.gauss_newton`: the iteration and sigma0 (eq. 3.9)
- :mod:`.datum`: the datum (a-priori coordinates, eq. 3.3, or the free network's inner constraints) and what it
  and the scale add to every target's covariance
- :mod:`.adjustment`: a block adjusted in rounds of blunder rejection; :mod:`.blunders`: the test, the variance
  components; :mod:`.localise`: which ray of a target is wrong; :mod:`.consistency`: distances and control
  against the images before the adjustment; :mod:`.diagnosis`: why normal equations broke down
- :mod:`.initial`: the block's initial values from the images alone (:mod:`.orientation`: relative orientation,
  resection, the whole network grown from the best pair); :mod:`.intersection`: forward intersection of targets
  from oriented photographs
"""
