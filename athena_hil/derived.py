"""Values derived from a validated configuration, for ``check-config`` and summaries."""

from __future__ import annotations

from athena_hil.config import RobotConfig, level_transitions


def derived_values(cfg: RobotConfig) -> dict:
    """Sampling ratios, the worst-case bus load and the planned transition between every
    pair of levels.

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
