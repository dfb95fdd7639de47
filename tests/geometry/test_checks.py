"""The shared argument checks raise the caller's exception type, with what was expected."""

import math

import numpy as np
import pytest

from geometry import (
    GeometryError,
    check_int,
    check_intrinsics,
    check_number,
    check_transform,
    check_vector,
    finite_or_none,
)


class CallerError(Exception):
    pass


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda e: check_number(math.nan, "x", error=e), "x must be a finite number"),
        (lambda e: check_number(True, "x", 0.0, 1.0, error=e), r"x .* in \[0.0, 1.0\]"),
        (lambda e: check_number(0.0, "t", 0.0, math.inf, low_open=True, what="a time", error=e),
         "t must be a time, a finite number > 0.0"),
        (lambda e: check_number(1.0, "p", 0.0, 1.0, high_open=True, error=e), r"\[0.0, 1.0\)"),
        (lambda e: check_int(0, "n", 1, error=e), "n must be an integer >= 1, got 0"),
        (lambda e: check_int(True, "n", error=e), "n must be an integer, got True"),
        (lambda e: check_int(2.0, "n", 1, error=e), "n must be an integer >= 1, got 2.0"),
        (lambda e: check_int(65, "n", 1, 64, hint="views", error=e), r"in 1..64, got 65 \(views\)"),
        (lambda e: check_vector((1.0, np.nan), 2, "v", e), "v must be 2 finite numbers"),
        (lambda e: check_vector("ab", 3, "v", e), "v must be 3 finite numbers"),
        (lambda e: check_transform(np.eye(3), "T", e), "4x4"),
        (lambda e: check_transform(np.diag([1.0, 1.0, 2.0, 1.0]), "T", e), "rigid"),
        (lambda e: check_intrinsics(np.eye(3) * 0.0, e), "pinhole"),
        (lambda e: check_intrinsics("K", e), "3x3 array of numbers"),
    ],
)  # fmt: skip
def test_each_check_raises_the_callers_exception_saying_what_is_wrong(call, message) -> None:
    with pytest.raises(CallerError, match=message):
        call(CallerError)
    with pytest.raises(GeometryError, match=message):  # the default, a ValueError
        call(GeometryError)


def test_good_values_pass_through_as_floats() -> None:
    assert check_number(np.float32(0.5), "x", 0.0, 1.0) == 0.5
    assert check_int(np.int64(3), "n", 1) == 3 and type(check_int(np.int64(3), "n")) is int
    np.testing.assert_array_equal(check_vector([1, 2, 3], 3, "v"), [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(check_transform(np.eye(4)), np.eye(4))
    assert finite_or_none(np.inf) is None and finite_or_none(np.float64(2.0)) == 2.0
