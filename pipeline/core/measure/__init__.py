"""Targets measured in the photographs: detection, sub-pixel centres, identification (the measure stage)."""
