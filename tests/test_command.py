"""Deflection -> velocity command (the paper's Definition 1) with hysteresis, clamping and NaN handling."""

from __future__ import annotations

import dataclasses
import itertools
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from athena_hil.config import load_config
from athena_hil.core.command import AxisCommand, CommandMapper, Deflection, MappedCommand, as_deflection


@pytest.fixture(scope="module")
def cfg():
    return load_config()


def _with(cfg, **command):
    return dataclasses.replace(cfg.command, **command)


def _d(x, y=0.0, z=0.0, twist=0.0) -> Deflection:
    """A deflection sample (device units)."""
    return Deflection(x, y, z, twist)


def _paper_level(d: float) -> float:
    """The paper's default partition, written out independently."""
    m = abs(d)
    v = 0.0 if m < 0.1 else (5.0 if m < 0.6 else 10.0)
    return math.copysign(v, d) if v else 0.0


def test_default_partition_without_hysteresis_is_the_papers(cfg):
    mapper = CommandMapper(_with(cfg, hysteresis=0.0))
    for d in (0.0, 0.05, 0.0999, 0.1, 0.3, 0.5999, 0.6, 0.8, 1.0, -0.1, -0.3, -0.6, -1.0, 0.59, 0.11, 0.09):
        out = mapper.map(_d(d, -d, d * 0.5))
        assert out.axes[0].v == _paper_level(d), d
        assert out.axes[1].v == _paper_level(-d), d
        assert out.axes[2].v == _paper_level(d * 0.5), d


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-1, 1), min_size=1, max_size=40))
def test_hysteresis_zero_is_the_papers_memoryless_mapping(cfg, seq):
    mapper = CommandMapper(_with(cfg, hysteresis=0.0))
    for d in seq:
        assert mapper.map(_d(d, 0, 0)).axes[0].v == _paper_level(d)


def test_a_max_per_level(cfg):
    mapper = CommandMapper(cfg.command)
    assert mapper.map(_d(0.3, 0.8, -0.8)).axes[:3] == (
        AxisCommand(5.0, 30.0, 1), AxisCommand(10.0, 60.0, 2), AxisCommand(-10.0, 60.0, 2))


def test_rest_carries_the_a_max_of_the_level_left(cfg):
    mapper = CommandMapper(cfg.command)
    assert mapper.map(_d(0, 0, 0)).axes[0] == AxisCommand(0.0, 0.0, 0)   # never moved
    mapper.map(_d(0.8, 0.3, 0))
    out = mapper.map(_d(0, 0, 0))
    assert out.axes[0] == AxisCommand(0.0, 60.0, 0)
    assert out.axes[1] == AxisCommand(0.0, 30.0, 0)


def test_hysteresis_holds_level_near_breakpoint(cfg):
    mapper = CommandMapper(cfg.command)            # breakpoints 0.1, 0.6; h = 0.05
    v = [mapper.map(_d(d, 0, 0)).axes[0].v for d in
         (0.59, 0.6, 0.58, 0.56, 0.5501, 0.5499, 0.59, 0.6, 0.12, 0.09, 0.051, 0.0499, 0.09, 0.1)]
    assert v == [5, 10, 10, 10, 10, 5, 5, 10, 5, 5, 5, 0, 0, 5]


def test_hysteresis_drops_several_levels_at_once(cfg):
    mapper = CommandMapper(cfg.command)
    mapper.map(_d(0.9, 0, 0))
    assert mapper.map(_d(0.02, 0, 0)).axes[0].level == 0
    mapper.map(_d(0.9, 0, 0))
    assert mapper.map(_d(0.3, 0, 0)).axes[0].level == 1


def test_sign_follows_deflection_with_held_level(cfg):
    mapper = CommandMapper(cfg.command)
    mapper.map(_d(0.3, 0, 0))
    assert mapper.map(_d(-0.08, 0, 0)).axes[0] == AxisCommand(-5.0, 30.0, 1)   # held by hysteresis


def test_chatter_on_a_breakpoint_is_suppressed(cfg):
    noisy = [0.6 + 0.02 * (-1) ** k for k in range(50)]
    memoryless = CommandMapper(_with(cfg, hysteresis=0.0))
    hyst = CommandMapper(cfg.command)
    changes = lambda m: _count_changes([m.map(_d(d, 0, 0)).axes[0].v for d in noisy])
    assert changes(memoryless) == 49
    assert changes(hyst) == 0


def _count_changes(vs):
    return sum(1 for a, b in itertools.pairwise(vs) if a != b)


def test_clamping_is_counted(cfg):
    mapper = CommandMapper(cfg.command)
    out = mapper.map(_d(1.5, -3.0, 0.5))
    assert out.clamped == (True, True, False, False)
    assert out.axes[0].v == 10.0 and out.axes[1].v == -10.0
    assert mapper.clamped_count == 2
    mapper.map(_d(1.0, -1.0, 1.0000001))
    assert mapper.clamped_count == 3
    assert mapper.nan_count == 0


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, "0.5", None, True])
def test_non_finite_or_non_numeric_maps_to_zero_and_is_counted(cfg, bad):
    mapper = CommandMapper(cfg.command)
    mapper.map(_d(0.8, 0.8, 0.8))
    out = mapper.map(_d(bad, 0.8, 0.8))
    assert out.non_finite == (True, False, False, False)
    assert out.any_non_finite
    assert out.axes[0].v == 0.0 and out.axes[0].level == 0
    assert out.axes[1].v == 10.0
    assert mapper.nan_count == 1
    assert mapper.clamped_count == 0


def test_twist_only_when_enabled(cfg):
    off = CommandMapper(cfg.command)
    assert not cfg.command.twist_enabled
    assert off.map(_d(0, 0, 0, 0.8)).axes[3] == AxisCommand(0.0, 0.0, 0)
    on = CommandMapper(_with(cfg, twist_enabled=True))
    tw = cfg.command.twist
    assert on.map(_d(0, 0, 0, -0.8)).axes[3] == AxisCommand(-tw.levels[1], tw.a_max[1], 2)
    assert on.map(Deflection(0, 0, 0)).axes[3].v == 0.0       # a reading without twist: twist 0


def test_twist_value_is_still_checked_when_disabled(cfg):
    mapper = CommandMapper(cfg.command)
    mapper.map(_d(0, 0, 0, math.nan))
    mapper.map(_d(0, 0, 0, 2.0))
    assert (mapper.nan_count, mapper.clamped_count) == (1, 1)


def test_wrong_length_is_an_error(cfg):
    with pytest.raises(ValueError, match="found 2 values"):
        CommandMapper(cfg.command).map([0.1, 0.2])
    with pytest.raises(ValueError, match=r"found 5 values, expected 3 \(x, y, z\) or 4"):
        CommandMapper(cfg.command).map((0.1, 0.2, 0.3, 0.4, 0.5))
    with pytest.raises(ValueError, match="found None, expected a Deflection"):
        CommandMapper(cfg.command).map(None)


def test_a_sequence_is_converted_to_a_deflection(cfg):
    """The one accepted shape is a Deflection; a list or tuple of 3 or 4 values is converted
    to one (3 values: twist 0) and maps exactly like it."""
    d = Deflection(0.3, -0.8, 1.5, 0.7)
    assert as_deflection(d) is d
    assert as_deflection([0.3, -0.8, 1.5, 0.7]) == d and type(as_deflection((0.3, -0.8, 1.5))) is Deflection
    assert as_deflection((0.3, -0.8, 1.5)).twist == 0.0
    on = _with(cfg, twist_enabled=True)
    assert CommandMapper(on).map([0.3, -0.8, 1.5, 0.7]) == CommandMapper(on).map(d)
    assert CommandMapper(on).map((0.3, -0.8, 1.5)) == CommandMapper(on).map(Deflection(0.3, -0.8, 1.5, 0.0))


def test_every_value_is_checked_also_for_a_deflection_of_plain_floats(cfg):
    """No sample skips the per-value checks: the counts follow every value of every sample."""
    mapper = CommandMapper(cfg.command)
    for sample in (_d(0.3, 0.2), _d(1.0, -1.0), _d(math.nan, 1.25, -0.5, -7.0), _d(0.0, 0.0)):
        mapper.map(sample)
    assert (mapper.nan_count, mapper.clamped_count) == (1, 2)


def test_commands_are_frozen_slotted_records(cfg):
    out = CommandMapper(cfg.command).map(_d(0.3))
    assert isinstance(out, MappedCommand)
    for record, field in ((out, "axes"), (out.axes[0], "v")):
        assert not hasattr(record, "__dict__")
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(record, field, None)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(*[st.one_of(st.floats(-1.0, 1.0), st.floats(allow_nan=True, allow_infinity=True))
                            for _ in range(4)]), min_size=1, max_size=30),
       st.booleans())
def test_plain_float_samples_map_as_numbers_of_any_other_type_do(cfg, samples, twist):
    """Plain floats and numpy float64 (a float subclass) map alike: the same commands, flags
    and counts, for 4 values and for 3 (twist 0)."""
    import numpy as np
    cfg = dataclasses.replace(cfg, command=dataclasses.replace(cfg.command, twist_enabled=twist))
    plain, numpy_fed = CommandMapper(cfg.command), CommandMapper(cfg.command)
    for sample in samples:
        assert plain.map(Deflection(*sample)) == numpy_fed.map(tuple(np.float64(v) for v in sample))
        assert plain.map(sample[:3]) == numpy_fed.map(Deflection(*(np.float64(v) for v in sample[:3])))
    assert (plain.clamped_count, plain.nan_count) == (numpy_fed.clamped_count, numpy_fed.nan_count)
