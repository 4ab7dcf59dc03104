"""Deflection -> velocity command (seed Definition 1) with hysteresis, clamping and NaN handling."""

from __future__ import annotations

import dataclasses
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from athena_hil.core.command import AxisCommand, CommandMapper
from athena_hil.config import load_config


@pytest.fixture(scope="module")
def cfg():
    return load_config()


def _with(cfg, **command):
    return dataclasses.replace(cfg.command, **command)


def _seed_level(d: float) -> float:
    """The issue's default partition, written out independently."""
    m = abs(d)
    v = 0.0 if m < 0.1 else (5.0 if m < 0.6 else 10.0)
    return math.copysign(v, d) if v else 0.0


def test_default_partition_without_hysteresis_is_the_seed(cfg):
    mapper = CommandMapper(_with(cfg, hysteresis=0.0))
    for d in (0.0, 0.05, 0.0999, 0.1, 0.3, 0.5999, 0.6, 0.8, 1.0, -0.1, -0.3, -0.6, -1.0, 0.59, 0.11, 0.09):
        out = mapper.map([d, -d, d * 0.5])
        assert out.axes[0].v == _seed_level(d), d
        assert out.axes[1].v == _seed_level(-d), d
        assert out.axes[2].v == _seed_level(d * 0.5), d


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-1, 1), min_size=1, max_size=40))
def test_hysteresis_zero_is_memoryless_seed_mapping(cfg, seq):
    mapper = CommandMapper(_with(cfg, hysteresis=0.0))
    for d in seq:
        assert mapper.map([d, 0, 0]).axes[0].v == _seed_level(d)


def test_a_max_per_level(cfg):
    mapper = CommandMapper(cfg.command)
    assert mapper.map([0.3, 0.8, -0.8]).axes[:3] == (
        AxisCommand(5.0, 30.0, 1), AxisCommand(10.0, 60.0, 2), AxisCommand(-10.0, 60.0, 2))


def test_rest_carries_the_a_max_of_the_level_left(cfg):
    mapper = CommandMapper(cfg.command)
    assert mapper.map([0, 0, 0]).axes[0] == AxisCommand(0.0, 0.0, 0)   # never moved
    mapper.map([0.8, 0.3, 0])
    out = mapper.map([0, 0, 0])
    assert out.axes[0] == AxisCommand(0.0, 60.0, 0)
    assert out.axes[1] == AxisCommand(0.0, 30.0, 0)


def test_hysteresis_holds_level_near_breakpoint(cfg):
    mapper = CommandMapper(cfg.command)            # breakpoints 0.1, 0.6; h = 0.05
    v = [mapper.map([d, 0, 0]).axes[0].v for d in
         (0.59, 0.6, 0.58, 0.56, 0.5501, 0.5499, 0.59, 0.6, 0.12, 0.09, 0.051, 0.0499, 0.09, 0.1)]
    assert v == [5, 10, 10, 10, 10, 5, 5, 10, 5, 5, 5, 0, 0, 5]


def test_hysteresis_drops_several_levels_at_once(cfg):
    mapper = CommandMapper(cfg.command)
    mapper.map([0.9, 0, 0])
    assert mapper.map([0.02, 0, 0]).axes[0].level == 0
    mapper.map([0.9, 0, 0])
    assert mapper.map([0.3, 0, 0]).axes[0].level == 1


def test_sign_follows_deflection_with_held_level(cfg):
    mapper = CommandMapper(cfg.command)
    mapper.map([0.3, 0, 0])
    assert mapper.map([-0.08, 0, 0]).axes[0] == AxisCommand(-5.0, 30.0, 1)   # held by hysteresis


def test_chatter_on_a_breakpoint_is_suppressed(cfg):
    noisy = [0.6 + 0.02 * (-1) ** k for k in range(50)]
    seed = CommandMapper(_with(cfg, hysteresis=0.0))
    hyst = CommandMapper(cfg.command)
    changes = lambda m: _count_changes([m.map([d, 0, 0]).axes[0].v for d in noisy])
    assert changes(seed) == 49
    assert changes(hyst) == 0


def _count_changes(vs):
    return sum(1 for a, b in zip(vs, vs[1:]) if a != b)


def test_clamping_is_counted(cfg):
    mapper = CommandMapper(cfg.command)
    out = mapper.map([1.5, -3.0, 0.5])
    assert out.clamped == (True, True, False, False)
    assert out.axes[0].v == 10.0 and out.axes[1].v == -10.0
    assert mapper.clamped_count == 2
    mapper.map([1.0, -1.0, 1.0000001])
    assert mapper.clamped_count == 3
    assert mapper.nan_count == 0


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, "0.5", None, True])
def test_non_finite_or_non_numeric_maps_to_zero_and_is_counted(cfg, bad):
    mapper = CommandMapper(cfg.command)
    mapper.map([0.8, 0.8, 0.8])
    out = mapper.map([bad, 0.8, 0.8])
    assert out.non_finite == (True, False, False, False)
    assert out.any_non_finite
    assert out.axes[0].v == 0.0 and out.axes[0].level == 0
    assert out.axes[1].v == 10.0
    assert mapper.nan_count == 1
    assert mapper.clamped_count == 0


def test_twist_only_when_enabled(cfg):
    off = CommandMapper(cfg.command)
    assert not cfg.command.twist_enabled
    assert off.map([0, 0, 0, 0.8]).axes[3] == AxisCommand(0.0, 0.0, 0)
    on = CommandMapper(_with(cfg, twist_enabled=True))
    tw = cfg.command.twist
    assert on.map([0, 0, 0, -0.8]).axes[3] == AxisCommand(-tw.levels[1], tw.a_max[1], 2)
    assert on.map([0, 0, 0]).axes[3].v == 0.0       # 3 values: twist 0


def test_twist_value_is_still_checked_when_disabled(cfg):
    mapper = CommandMapper(cfg.command)
    mapper.map([0, 0, 0, math.nan])
    mapper.map([0, 0, 0, 2.0])
    assert (mapper.nan_count, mapper.clamped_count) == (1, 1)


def test_wrong_length_is_an_error(cfg):
    with pytest.raises(ValueError, match="found 2 values"):
        CommandMapper(cfg.command).map([0.1, 0.2])


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(*[st.one_of(st.floats(-1.0, 1.0), st.floats(allow_nan=True, allow_infinity=True))
                            for _ in range(4)]), min_size=1, max_size=30),
       st.booleans())
def test_plain_float_samples_map_as_numbers_of_any_other_type_do(cfg, samples, twist):
    """Plain floats in [-1, 1] take a shortcut past the per-value checks; numpy float64 (a
    float subclass) takes the full path: both give the same commands, flags and counts."""
    import numpy as np
    cfg = dataclasses.replace(cfg, command=dataclasses.replace(cfg.command, twist_enabled=twist))
    plain, numpy_fed = CommandMapper(cfg.command), CommandMapper(cfg.command)
    for sample in samples:
        assert plain.map(sample) == numpy_fed.map(tuple(np.float64(v) for v in sample))
        assert plain.map(sample[:3]) == numpy_fed.map(tuple(np.float64(v) for v in sample[:3]))
    assert (plain.clamped_count, plain.nan_count) == (numpy_fed.clamped_count, numpy_fed.nan_count)
