"""service.pointcloud.validation: as_points, the one check of a cloud, and ValidatedPoints."""

import numpy as np
import pytest

from service.errors import InvalidPointCloud, TooManyPoints
from service.pointcloud.validation import ValidatedPoints, as_points

# --------------------------------------------------------------------------------------------
# as_points
# --------------------------------------------------------------------------------------------


def test_as_points_accepts_lists_and_returns_float32_contiguous_copy():
    data = np.arange(60, dtype=np.float64).reshape(20, 3)[:, ::-1]  # non-contiguous view
    out = as_points(data)
    assert out.dtype == np.float32 and out.flags.c_contiguous and out.shape == (20, 3)
    np.testing.assert_array_equal(out, data)
    out[0, 0] = -1
    assert data[0, 0] != -1  # a copy, never a view of the caller's array
    assert as_points(data.tolist()).shape == (20, 3)
    assert as_points(np.ones((16, 3), dtype=np.int32)).dtype == np.float32


@pytest.mark.parametrize(
    ("data", "exc", "match"),
    [
        (np.zeros((10, 2)), InvalidPointCloud, r"\(N, 3\) array of numbers; got shape \(10, 2\)"),
        (np.zeros(30), InvalidPointCloud, r"got shape \(30,\)"),
        ([[1, 2, 3], [4, 5]] * 10, InvalidPointCloud, "rows have different lengths"),
        ([[1, 2, "x"]] * 20, InvalidPointCloud, "must contain only numbers"),
        ([[1, 2, None]] * 20, InvalidPointCloud, "must contain only numbers"),
        (np.ones((20, 3), dtype=bool), InvalidPointCloud, "must contain only numbers"),
        (np.zeros((2, 3)), InvalidPointCloud, "points has 2 points; at least 16 are needed"),
        ([], InvalidPointCloud, "has 0 points"),
        (np.full((20, 3), 1e30), InvalidPointCloud, r"coordinates up to 1e\+30 are implausible"),
    ],
)
def test_as_points_rejects(data, exc, match):
    with pytest.raises(exc, match=match):
        as_points(data)


def test_as_points_reports_first_non_finite_row():
    xyz = np.zeros((20, 3))
    xyz[3, 1] = np.nan
    xyz[9, 0] = np.inf
    with pytest.raises(InvalidPointCloud, match=r"NaN or infinite values \(first at row 3\)"):
        as_points(xyz)


def test_as_points_limits_and_name():
    with pytest.raises(TooManyPoints, match="points has 1000001 points; the limit is 1000000"):
        as_points(np.zeros((1_000_001, 3)), max_points=1_000_000)
    assert as_points(np.zeros((1000, 3)), max_points=1000).shape == (1000, 3)
    assert as_points(np.zeros((1, 3)), min_points=1).shape == (1, 3)
    with pytest.raises(InvalidPointCloud, match="^query has 3 points"):
        as_points(np.zeros((3, 3)), name="query")


def test_float32_and_float64_clouds_are_checked_alike():
    for dtype in (np.float32, np.float64):
        xyz = np.zeros((20, 3), dtype=dtype)
        xyz[4, 2] = -2e6
        with pytest.raises(InvalidPointCloud, match=r"coordinates up to 2e\+06 are implausible"):
            as_points(xyz)
    big = np.full((20, 3), np.iinfo(np.int64).min)  # abs() of it overflows in int64
    with pytest.raises(InvalidPointCloud, match=r"up to 9.22e\+18 are implausible"):
        as_points(big)


# --------------------------------------------------------------------------------------------
# ValidatedPoints
# --------------------------------------------------------------------------------------------


def test_validated_points_are_only_counted_again():
    xyz = as_points(np.arange(60, dtype=np.float64).reshape(20, 3))
    checked = ValidatedPoints(xyz)
    assert len(checked) == 20 and not xyz.flags.writeable  # it stays what was validated
    assert as_points(checked) is xyz  # no copy, no second pass over the points
    with pytest.raises(TooManyPoints, match="^points has 20 points; the limit is 10$"):
        as_points(checked, max_points=10)
    with pytest.raises(InvalidPointCloud, match="^query has 20 points; at least 32 are needed"):
        as_points(checked, min_points=32, name="query")


@pytest.mark.parametrize(
    "xyz",
    [
        np.zeros((20, 3)),  # float64: not what as_points returns
        np.zeros((20, 2), dtype=np.float32),
        np.zeros((3, 20), dtype=np.float32).T,  # not C-contiguous
        [[0.0, 0.0, 0.0]] * 20,
    ],
)
def test_validated_points_hold_only_what_as_points_returns(xyz):
    with pytest.raises(TypeError, match="from as_points"):
        ValidatedPoints(xyz)
