"""Covariance propagation: ``C_y = J C_x J^T``, with the Jacobian analytic or by checked central differences.

Analytic Jacobians are used where they are cheap to write; where a function is
a chain of decompositions (the DLT to c, xp, yp of eq. 3.10-3.12, the unit
change of the DLT parameters), :func:`numeric_jacobian` differentiates it by
central differences and checks the step: the same Jacobian at half the step
must agree, else the function is not smooth enough there to propagate a
covariance through it.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

REL_STEP = 1e-7  # central-difference step relative to max(1, |x_i|)
AGREEMENT = 1e-4  # relative difference allowed between the Jacobians at the step and half of it


class NotDifferentiable(ArithmeticError):
    """The function is not smooth at the point: central differences at two steps disagree."""


def _central(f: Callable, x: np.ndarray, rel_step: float) -> np.ndarray:
    x = np.asarray(x, float)
    cols = []
    for i in range(len(x)):
        h = rel_step * max(1.0, abs(x[i]))
        xp, xm = x.copy(), x.copy()
        xp[i] += h
        xm[i] -= h
        cols.append((np.asarray(f(xp), float) - np.asarray(f(xm), float)) / (2 * h))
    return np.stack(cols, axis=-1)


def numeric_jacobian(f: Callable, x: np.ndarray, rel_step: float = REL_STEP, check: bool = True) -> np.ndarray:
    """Jacobian of ``f`` at ``x`` by central differences.

    Parameters
    ----------
    f : callable mapping an (n,) ndarray to an (m,) ndarray
    x : (n,) ndarray
    rel_step : step relative to ``max(1, |x_i|)``
    check : also differentiate at half the step and require agreement to :data:`AGREEMENT`

    Returns
    -------
    (m, n) ndarray

    Raises
    ------
    NotDifferentiable where the two steps disagree.
    """
    J = _central(f, x, rel_step)
    if check:
        J2 = _central(f, x, rel_step / 2)
        scale = max(float(np.abs(J).max()), 1e-300)
        if not np.abs(J - J2).max() <= AGREEMENT * scale:
            raise NotDifferentiable(f"central differences disagree by {np.abs(J - J2).max() / scale:.1e} "
                                    "(relative) between two steps")
    return J


def propagate(J: np.ndarray, C: np.ndarray) -> np.ndarray:
    """``J C J^T`` for one (m, n) Jacobian or a stack of them, (k, m, n) with (k, n, n) covariances."""
    return np.matmul(np.matmul(J, C), np.swapaxes(J, -1, -2))
