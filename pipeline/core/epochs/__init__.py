"""Two surveys of one tower (beyond the paper): :mod:`.congruence`, the congruence test of two epochs (global test
against F, the datum from the targets found stable by an S-transformation, the localisation of moved targets, the
test per target and the minimal detectable displacement).
"""
