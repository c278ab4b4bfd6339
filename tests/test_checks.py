"""The shared checks of counts and numbers (tensegrax/checks.py): bools, NaN, strings and bounds."""
import numpy as np
import pytest

from tensegrax import checks
from tensegrax.checks import check_int, check_number, is_int, is_number


@pytest.mark.parametrize("v,least,ok", [(1, 1, True), (np.int64(3), 1, True), (0, 0, True), (0, 1, False),
                                        (-2, None, True), (True, 0, False), (2.0, 1, False), ("3", 1, False),
                                        (None, 1, False), (np.float32(2), 1, False)])
def test_is_int_takes_integers_only_and_never_a_bool(v, least, ok):
    assert is_int(v, least) is ok


@pytest.mark.parametrize("v,least,above,ok", [(0.5, None, 0, True), (0, 0, None, True), (0, None, 0, False),
                                              (np.float32(1e-3), None, 0, True), (3, 3, 2, True),
                                              (float("nan"), None, None, False), (float("inf"), 0, None, False),
                                              (-1e-9, 0, None, False), (True, None, None, False),
                                              ("1e-3", None, None, False), (None, None, None, False)])
def test_is_number_takes_finite_reals_within_the_bounds(v, least, above, ok):
    assert is_number(v, least, above) is ok


def test_the_raising_checks_name_the_value_and_the_bound():
    check_int("n", 4)
    check_int("pool", None, none_ok=True)
    check_number("tol", 1e-3, above=0)
    with pytest.raises(ValueError, match=r"^pool must be an integer >= 1 or None, got 0$"):
        check_int("pool", 0, none_ok=True)
    with pytest.raises(ValueError, match=r"^steps must be an integer >= 0, got True$"):
        check_int("steps", True, least=0)
    with pytest.raises(ValueError, match=r"^tol must be a finite number > 0, got nan$"):
        check_number("tol", float("nan"), above=0)
    with pytest.raises(ValueError, match=r"^gap must be a finite number >= 0.5 > 1, got 0.7$"):
        check_number("gap", 0.7, least=0.5, above=1)


def test_nearest_existing_is_the_closest_part_of_a_path_that_exists(tmp_path):
    (tmp_path / "afile").write_text("x")
    assert checks.nearest_existing(tmp_path) == tmp_path
    assert checks.nearest_existing(tmp_path / "a" / "b") == tmp_path
    assert checks.nearest_existing(tmp_path / "afile" / "c") == tmp_path / "afile"
