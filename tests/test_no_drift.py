"""No uncommanded motion (docs/smoothing.md, "Lag"): through the whole chain (athena_hil.core.cycle,
stepped, with its watchdog), per Cartesian axis and for the twist channel,

- the tip's offset from the integral of the watchdog's targets stays within v_top * dt;
- a zero-mean periodic deflection moves the tip less than 0.1 mm per minute;
- the speed never exceeds the top level, and it rises only toward a speed the watchdog
  allows in this cycle or allowed in one of the two before it (the settle of a running
  acceleration lasts at most dt / SETTLE_JERK_FACTOR, about one tick);
- |a| <= the largest a_max of the staircase.

The cases that a replan over a fixed dt at every change gets wrong first, then hypothesis
over ten minutes of random deflections, oscillation at the input rate among them.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple, Sequence

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from athena_hil.config import RobotConfig, load_config
from athena_hil.core.cycle import Cycle, CycleInput
from athena_hil.core.kinematics import Kinematics

CFG = load_config()
KIN = Kinematics.from_config(CFG)
T_S = CFG.timing.setpoint_period_s
U = CFG.timing.ticks_per_input
DT = CFG.timing.accel_time_s
V_TOP = CFG.command.staircase.levels[-1]
A_TOP = max(CFG.command.staircase.a_max)
X0 = CFG.initial_tip_mm
# The workspace opened: no box, only the l_ins range and the cone, both wide.
OPEN = dataclasses.replace(CFG, limits=dataclasses.replace(CFG.limits, workspace=dataclasses.replace(
    CFG.limits.workspace, box_mm=None, l_ins_mm=(100.0, 400.0), cone_half_angle_rad=1.0)))
TWIST = dataclasses.replace(CFG, command=dataclasses.replace(CFG.command, twist_enabled=True))

Deflections = Callable[[int], Sequence[float]]     # input sample number -> (x, y, z, twist)


class Recorded(NamedTuple):
    """Per tick of a stepped run: the watchdog's targets and the smoother's output, x y z q4."""
    targets: np.ndarray         # (ticks, 4): v_target of each channel
    position: np.ndarray        # (ticks, 4): mm, mm, mm, rad
    velocity: np.ndarray
    acceleration: np.ndarray
    states: tuple[str, ...]

    def offset(self, start: Sequence[float]) -> np.ndarray:
        """Displacement since the start minus the integral of the targets (ticks, 4)."""
        return self.position - np.asarray(start) - np.cumsum(self.targets, axis=0) * T_S


def step(cfg: RobotConfig, deflection: Deflections, samples: int, start=X0, q4_rad: float = 0.0,
         rest_ticks: int = 0) -> Recorded:
    """Run the cycle for ``samples`` input samples (and ``rest_ticks`` more with the hand off)."""
    cycle = Cycle(cfg, KIN, start, q4_rad)
    rows, states = [], []
    for k in range(samples * U + rest_ticks):
        sample = None
        if k % U == 0:
            sample = tuple(deflection(k // U)) if k < samples * U else (0.0, 0.0, 0.0, 0.0)
        r = cycle.step(CycleInput(k, sample))
        o = r.output
        rows.append(([t[0] for t in r.targets.targets],
                     (o.x_mm, o.y_mm, o.z_mm, o.q4_rad), (o.vx_mm_s, o.vy_mm_s, o.vz_mm_s, o.dq4_rad_s),
                     (o.ax_mm_s2, o.ay_mm_s2, o.az_mm_s2, o.ddq4_rad_s2)))
        states.append(r.state.name)
    t, p, v, a = (np.array(col, dtype=float) for col in zip(*rows, strict=True))
    return Recorded(t, p, v, a, tuple(states))


def assert_no_uncommanded_motion(rec: Recorded, cfg: RobotConfig, start=X0, q4_rad: float = 0.0) -> None:
    """The four properties of the module docstring, on every tick of ``rec``."""
    st_, tw = cfg.command.staircase, cfg.command.twist
    v_top = np.array([st_.levels[-1]] * 3 + [tw.levels[-1]])
    a_top = np.array([max(st_.a_max)] * 3 + [max(tw.a_max)])
    channels = 4 if cfg.command.twist_enabled else 3
    offset = np.abs(rec.offset((*start, q4_rad)))[:, :channels]
    assert (offset.max(axis=0) <= v_top[:channels] * DT).all(), offset.max(axis=0)
    speed = np.abs(rec.velocity)[:, :channels]
    assert (speed.max(axis=0) <= v_top[:channels] * (1 + 1e-12)).all(), speed.max(axis=0)
    assert (np.abs(rec.acceleration)[:, :channels].max(axis=0) <= a_top[:channels] * (1 + 1e-9)).all()
    allowed = np.abs(rec.targets)[:, :channels]
    recent = np.maximum(allowed, np.maximum(np.roll(allowed, 1, axis=0), np.roll(allowed, 2, axis=0)))
    recent[:2] = np.maximum.accumulate(allowed[:2], axis=0)
    rises = speed[1:] > speed[:-1] + 1e-12
    excess = np.where(rises, speed[1:] - recent[1:], 0.0)
    assert excess.max() <= 1e-9, (excess.max(), np.unravel_index(excess.argmax(), excess.shape))


# --------------------------------------------------------------------- cases a fixed-dt replan gets wrong
def test_a_zero_mean_hand_oscillation_does_not_walk_the_tip():
    """y deflection +1, -1, -1, +1, ... one input sample each, 2.4 s (one replan over dt per
    sample walks the tip 11.1 mm): the tip stays within v_top * dt of the integral of the
    targets and comes to rest where that integral (0) is, give or take part of the lag."""
    pattern = (1.0, -1.0, -1.0, 1.0)
    rec = step(CFG, lambda n: (0.0, pattern[n % 4], 0.0, 0.0), 24, rest_ticks=100)
    assert_no_uncommanded_motion(rec, CFG)
    assert rec.states[-1] == "RUNNING" and abs(rec.targets[:, 1].sum() * T_S) < 1e-12
    assert abs(rec.position[-1, 1] - X0[1]) < 0.5 * V_TOP * DT


def test_a_reversal_the_watchdog_slows_never_exceeds_the_top_level():
    """-x from 8 mm inside box.x_max, +x 0.3 s later: the watchdog slows the reversal toward
    x_max (replanned over dt from a = 55 mm/s^2 at every rescale, |vx| reaches 12.73 mm/s).
    The acceleration is ramped out toward each new target: |vx| <= 10, and it rises only
    toward an allowed speed."""
    start = (CFG.limits.workspace.box_mm[0][1] - 8.0, X0[1], X0[2])
    rec = step(CFG, lambda n: (-1.0 if n < 3 else 1.0, 0.0, 0.0, 0.0), 60, start)
    assert_no_uncommanded_motion(rec, CFG, start)
    assert "SLOWING" in rec.states                  # the watchdog did scale the reversal
    assert np.abs(rec.velocity[:, 0]).max() <= V_TOP


def test_a_twist_reversal_near_its_limit_never_exceeds_the_top_level():
    """The twist channel the same (0.47 rad/s against a top level of 0.4 with a replan over
    dt at every rescale): q4 from 2.8 rad, -twist then +twist at the next sample, toward
    q4_max = 3.1."""
    rec = step(TWIST, lambda n: (0.0, 0.0, 0.0, -1.0 if n < 1 else 1.0), 30, X0, 2.8)
    assert_no_uncommanded_motion(rec, TWIST, X0, 2.8)
    assert np.abs(rec.velocity[:, 3]).max() <= TWIST.command.twist.levels[-1] * (1 + 1e-12)
    assert rec.position[:, 3].max() < TWIST.limits.joints.position[3][1]


# --------------------------------------------------------------------- periodic input
PATTERNS = {
    "+1 -1 -1 +1 per sample": (1.0, -1.0, -1.0, 1.0),
    "asymmetric 10 against 2 x -5": (1.0, -0.3, -0.3),
    "levels and rests": (1.0, 1.0, -1.0, -1.0, 0.0, 0.0, 0.3, -0.3),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(PATTERNS))
def test_a_zero_mean_periodic_deflection_moves_less_than_0_1_mm_per_minute(name):
    """With the box opened (one replan over dt per sample: 121.8 mm in 20 s), three minutes of
    a zero-mean periodic deflection on y: after the first minute (the tip settles into the
    pattern's lag) the tip is where it was a minute before, at the same phase, within 0.1 mm."""
    pattern = PATTERNS[name]
    per_minute = round(60.0 / (T_S * U * len(pattern))) * len(pattern)     # whole periods
    rec = step(OPEN, lambda n: (0.0, pattern[n % len(pattern)], 0.0, 0.0), 3 * per_minute)
    y = rec.position[::per_minute * U, 1]                   # the same phase, every minute
    assert abs(rec.targets[:, 1].sum() * T_S) < 1e-9         # zero-mean: 10 mm/s against 2 x 5
    assert np.abs(np.diff(y[1:])).max() < 0.1, np.diff(y)
    assert_no_uncommanded_motion(rec, OPEN)


# --------------------------------------------------------------------- random input
LEVELS = (-1.0, -0.8, -0.3, 0.0, 0.0, 0.3, 0.8, 1.0)
segment = st.one_of(
    # a held deflection: some samples of one (x, y, z)
    st.tuples(st.integers(1, 20), st.tuples(*(st.sampled_from(LEVELS + (0.05, 0.62)) for _ in range(3)))),
    # oscillation at the input rate: +-level on each axis, flipping every sample
    st.tuples(st.integers(2, 40).map(lambda n: -n),
              st.tuples(*(st.sampled_from((-1.0, -0.3, 0.0, 0.3, 1.0)) for _ in range(3)))),
)
MINUTES = 10.0
EXAMPLES = 5


def _deflections(segments) -> Deflections:
    """The segments repeated to fill the run: held deflections and input-rate oscillations."""
    flat: list[tuple[float, float, float, float]] = []
    for count, d in segments:
        if count > 0:
            flat += [(*d, 0.0)] * count
        else:
            flat += [tuple(c * (1 if i % 2 else -1) for c in d) + (0.0,) for i in range(-count)]
    return lambda n: flat[n % len(flat)]


@pytest.mark.slow
@settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
          phases=(Phase.explicit, Phase.generate), suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(segment, min_size=3, max_size=25), st.tuples(*(st.floats(-8.0, 8.0) for _ in range(3))))
def test_ten_minutes_of_random_input_keep_every_property(segments, offset_mm):
    """EXAMPLES runs of MINUTES / EXAMPLES each, in the shipped workspace: the hand pushes into
    the box's faces, the watchdog scales and stops axes at any tick, and still every tick
    keeps the properties."""
    start = tuple(x + d for x, d in zip(X0, offset_mm, strict=True))
    samples = round(MINUTES / EXAMPLES * 60.0 / (T_S * U))
    rec = step(CFG, _deflections(segments), samples, start, rest_ticks=60)
    assert all(s in ("RUNNING", "SLOWING") for s in rec.states), set(rec.states)
    assert_no_uncommanded_motion(rec, CFG, start)
