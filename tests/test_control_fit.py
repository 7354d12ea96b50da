"""Round 1's check of the control against the block (pipeline.core.block.consistency.check_control_fit): held to
the control's sigmas, or, with a misfit of the lens in round 1, to 2 % of the control's extent as well
(docs/refusals.md)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from pipeline.core.block.consistency import check_control_fit
from pipeline.errors import PipelineError

GIVEN = np.array([[0.0, 40.0, 13.5], [38.0, 12.0, 13.5], [-30.0, -26.0, 13.5], [25.0, -31.0, 13.5],
                  [-39.0, 8.0, 13.5]])  # five low targets of a tower, m
SIGMA = 0.003


def _block():
    return SimpleNamespace(control_index=np.arange(len(GIVEN)), control_X=GIVEN,
                           control_sigma=np.full(GIVEN.shape, SIGMA), point_ids=np.array([f"C{i}" for i in range(5)]))


def _adjusted(offsets):
    X = GIVEN.copy()
    X[:, 0] += offsets
    return X


def test_a_bent_block_is_held_to_the_sigmas_without_a_misfit():
    """Centimetres off, ten times the sigmas: a contradiction when the model fits."""
    X = _adjusted(np.array([0.02, -0.01, 0.023, 0.0, -0.015]))
    with pytest.raises(PipelineError, match="do not fit the images"):
        check_control_fit(_block(), X, X, alpha=0.001)


def test_a_lens_not_yet_calibrated_may_bend_the_block_by_two_percent():
    """The same centimetres on a control of some 35 m extent, with a misfit of the lens: not evidence of a wrong
    coordinate (the calibrate stage, with the lens modelled, holds them to their sigmas)."""
    X = _adjusted(np.array([0.02, -0.01, 0.023, 0.0, -0.015]))
    check_control_fit(_block(), X, X, alpha=0.001, bend_share=0.02)


def test_a_wrong_coordinate_is_refused_even_with_a_misfit():
    X = _adjusted(np.array([0.0, 0.0, 2.0, 0.0, 0.0]))  # a typing error of 2 m in one X
    with pytest.raises(PipelineError, match="C2 2 m"):
        check_control_fit(_block(), X, X, alpha=0.001, bend_share=0.02)
