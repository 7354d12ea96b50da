"""tower-inspect: photogrammetric inspection of hyperbolic cooling towers.

After I. C. Barbalata (1980), *Analytical photogrammetric measurements related
to hyperbolic cooling towers*, ISPRS Congress, Hamburg, Commission V.
"""

__version__ = "0.1.0"
