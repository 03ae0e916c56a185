import numpy as np
import pytest

from kinematics import ShapeError, check_shape


def test_check_shape_accepts_batches_and_converts_to_float():
    out = check_shape([[1, 2, 3], [4, 5, 6]], "(..., 3)", "p_lab")
    assert out.dtype == np.float64 and out.shape == (2, 3)
    assert check_shape(np.zeros(3), "(..., 3)", "p").shape == (3,)


def test_check_shape_message_says_expected_and_got():
    with pytest.raises(ShapeError, match=r"Expected `T` to have shape \(\.\.\., 4, 4\), got \(3, 4\)\."):
        check_shape(np.zeros((3, 4)), "(..., 4, 4)", "T")


def test_named_dimensions_must_agree():
    check_shape(np.zeros((5, 3, 3)), "(N, M, M)", "R")
    with pytest.raises(ShapeError, match="got"):
        check_shape(np.zeros((5, 3, 4)), "(N, M, M)", "R")


def test_exact_rank_without_ellipsis_and_hint():
    with pytest.raises(ShapeError, match="filter the marker positions"):
        check_shape(np.zeros((2, 3, 3)), "(3, 3)", "R", hint="filter the marker positions instead.")
    with pytest.raises(ShapeError, match="numeric"):
        check_shape("abc", "(3,)", "v")
