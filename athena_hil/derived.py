"""Values derived from a validated configuration, for ``check-config`` and summaries."""

from __future__ import annotations

import math

from athena_hil.config import RobotConfig, level_transitions, setpoint_resolution_tip_mm


def derived_values(cfg: RobotConfig) -> dict:
    """Sampling ratios, the worst-case bus load, the acceleration and jerk limits of the
    smoothing (per axis, and the tip's vector maximum), the lag bound, the tip effect of
    the encoder resolution, and the planned transition between every pair of levels.

    The plans come from :func:`athena_hil.core.smoothing.plan_transition`, the same
    function the smoother runs, so this table is what the robot will do.
    """
    from athena_hil.core.smoothing import plan_transition

    t = cfg.timing
    channels = [("transitions", "mm", cfg.command.staircase)]
    if cfg.command.twist_enabled:
        channels.append(("twist_transitions", "rad", cfg.command.twist))
    from athena_hil.drivers.busload import config_bus_load

    out = {
        "rate_hz": t.rate_hz,
        "input_rate_hz": 1.0 / t.input_period_s,
        "u_ticks_per_input": t.ticks_per_input,
        "ticks_per_accel": t.ticks_per_accel,
        "bus_load": config_bus_load(cfg).describe(),
        "acceleration_limits": acceleration_limits(cfg),
        "lag_bound_mm": cfg.command.staircase.levels[-1] * t.accel_time_s,
        "setpoint_resolution_tip_mm": setpoint_resolution_tip_mm(cfg),
    }
    for key, unit, st in channels:
        rows = []
        for v_from, v_to, a_lim in level_transitions(st):
            plan = plan_transition(v_from, 0.0, v_to, a_lim, t.ticks_per_accel, t.setpoint_period_s)
            rows.append({f"from_{unit}_s": v_from, f"to_{unit}_s": v_to,
                         f"a_limit_{unit}_s2": a_lim, "kind": plan.kind,
                         "duration_s": plan.ticks * t.setpoint_period_s,
                         f"peak_a_{unit}_s2": plan.peak_a, f"jerk_{unit}_s3": plan.jerk,
                         "t_ramp_up_s": plan.t_ramp_up_s, "t_const_s": plan.t_const_s,
                         "t_ramp_down_s": plan.t_ramp_down_s})
        out[key] = rows
    return out


def acceleration_limits(cfg: RobotConfig) -> dict:
    """The smoother limits each Cartesian axis on its own (docs/safety.md): |a| <= the a_max
    of the levels involved, per axis; three axes at their limit together give the tip up to
    sqrt(3) times that as a vector.  Jerk: the paper's Eq. 7 at the top level, and the caps
    of the quickest S-curves and of a settle (docs/smoothing.md)."""
    from athena_hil.core.smoothing import SETTLE_JERK_FACTOR, STRETCH_JERK_FACTOR

    st, dt = cfg.command.staircase, cfg.timing.accel_time_s
    a_top, v_top = max(st.a_max), st.levels[-1]
    t_act = 2.0 * v_top / a_top - dt          # Eq. 7 from rest to the top level
    return {
        "limit": "per axis: |a| <= a_max on each Cartesian axis on its own; the tip vector up to sqrt(3) x a_max",
        "per_axis_mm_s2": a_top,
        "vector_max_mm_s2": math.sqrt(3.0) * a_top,
        "eq7_jerk_mm_s3": a_top / ((dt - t_act) / 2.0) if 0.0 < t_act < dt else None,
        "quickest_jerk_mm_s3": STRETCH_JERK_FACTOR * a_top / dt,
        "settle_jerk_min_mm_s3": SETTLE_JERK_FACTOR * a_top / dt,
    }
