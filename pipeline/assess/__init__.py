"""Every judgement of a survey, once (the assess stage, ``assess/findings.json``): pure functions of the fit's
and the comparison's outputs, without I/O; the report, the fleet index and the dashboard print what they return.

- :mod:`.statistics`: the numbers of the deviations, the adjustment and the comparison, the tolerance verdict
- :mod:`.zones`: the zones of concern (tolerance ``T``, local ``L``, deformation ``Z``, movement ``M``), each with
  its targets, place, size, peak and sigma, grouped on the fit's neighbours
- :mod:`.rules`: the decision rules: the recommendation, its level and the next survey date
- :mod:`.limits`: what the survey cannot decide; the adjustments that did not converge
- :mod:`.findings`: all of it as one record (:func:`.findings.assess`) and the per-target table of the zones
"""
