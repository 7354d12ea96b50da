"""Convergence as a value: what every iterative estimator of the pipeline returns beside its estimate."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Convergence:
    """Whether an iterative computation met its criterion, in how many iterations, and its last step.

    Attributes
    ----------
    converged : bool, the criterion was met within ``max_iterations``
    iterations : int, iterations run
    max_iterations : int, iterations allowed
    last_step : float, the last iteration's step, in the unit ``criterion`` states
    criterion : str, the stopping rule and the unit of ``last_step``
    """

    converged: bool
    iterations: int
    max_iterations: int
    last_step: float
    criterion: str

    def record(self) -> dict:
        """The fields as JSON values."""
        return {"converged": self.converged, "iterations": self.iterations, "max_iterations": self.max_iterations,
                "last_step": self.last_step, "criterion": self.criterion}
