import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from tensegrax import robot
from tensegrax.sim.common import actuator_bounds, validate_pressures

LO, HI = actuator_bounds()


def test_wrong_shape(settler):
    with pytest.raises(ValueError, match=r"shape \[B, 40\]"):
        settler.settle(np.full((3, 39), 0.4))
    with pytest.raises(ValueError, match="shape"):
        settler.settle(np.full((2, 4, 40), 0.4))


def test_empty_batch(settler):
    with pytest.raises(ValueError, match="empty"):
        settler.settle(np.zeros((0, 40)))


def test_nan_and_inf_name_row_and_channel(settler):
    u = np.full((4, 40), 0.4)
    u[2, 17] = np.nan
    with pytest.raises(ValueError, match=r"\(2, 17\)"):
        settler.settle(u)
    u[2, 17] = np.inf
    with pytest.raises(ValueError, match="non-finite"):
        settler.settle(u, clip=True)  # clipping never hides NaN/inf


def test_out_of_range_names_row_and_channel_or_clips(settler):
    u = np.full((3, 40), 0.4)
    u[1, 5] = 0.75
    with pytest.raises(ValueError, match=r"actuator range.*\(1, 5\)"):
        settler.settle(u)
    np.testing.assert_array_equal(validate_pressures(u, LO, HI, clip=True)[1, 5], 0.6)


def test_float32_bounds_are_the_bounds(settler):
    """Pressures from float32 arrays (the learner's dtype) sit up to 2.4e-8 MPa past 0.6: still in range."""
    u = np.where(np.arange(40) % 2 == 0, HI, LO)[None].astype(np.float32)
    assert (u.astype(float) > HI).any()
    out = validate_pressures(u, LO, HI)
    assert np.all(out >= LO) and np.all(out <= HI) and np.abs(out - u).max() < 1e-7
    assert settler.settle(u).converged.shape == (1,)
    with pytest.raises(ValueError, match="actuator range"):
        validate_pressures(HI[None] + 2e-6, LO, HI)  # beyond the 1 Pa tolerance it is out of range


def test_sample_uniform_rejects_nonpositive():
    with pytest.raises(ValueError):
        robot.sample_uniform(np.random.default_rng(0), 0)


@settings(max_examples=60, deadline=None)
@given(hnp.arrays(np.float64, hnp.array_shapes(min_dims=1, max_dims=3, max_side=45),
                  elements=st.floats(allow_nan=True, allow_infinity=True, width=64)))
def test_validation_property(u):
    """Any array either validates to a finite in-range [B, 40] batch or raises ValueError."""
    try:
        out = validate_pressures(u, LO, HI)
    except ValueError:
        return
    assert out.ndim == 2 and out.shape[1] == 40
    assert np.all(np.isfinite(out)) and np.all(out >= LO) and np.all(out <= HI)


def test_complex_and_non_numeric_pressures_are_refused(settler):
    lo, hi = LO, HI
    u = np.full((2, 40), 0.4)
    with pytest.raises(ValueError, match="real numbers"):
        validate_pressures(u + 1e-3j, lo, hi)
    with pytest.raises(ValueError, match="real numbers"):
        validate_pressures(np.array([["0.4"] * 40]), lo, hi)
    with pytest.raises(ValueError, match="real numbers"):
        settler.settle(u.astype(complex))
