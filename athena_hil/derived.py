"""Values derived from a validated configuration, for ``check-config`` and summaries."""

from __future__ import annotations

from .config import RobotConfig, level_transitions


def derived_values(cfg: RobotConfig) -> dict:
    """Sampling ratios and the per-transition plan quantities of the level staircase."""
    t = cfg.timing
    dt = t.accel_time_s
    transitions = []
    for v_from, v_to, a_lim in level_transitions(cfg.command.staircase):
        dv = abs(v_to - v_from)
        if dv >= a_lim * dt:
            kind, jerk = "stretched beyond dt (a_max too small)", None
        elif dv <= a_lim * dt / 2:
            # Triangle: the peak a_p = 2 dv / dt is below a_max; jerk = a_p / (dt / 2).
            kind, jerk = "no constant-acceleration phase (peak below a_max)", 4 * dv / dt**2
        else:
            t_const = 2 * dv / a_lim - dt           # seed Eq. 7
            kind, jerk = "seed Eq. 7", a_lim / ((dt - t_const) / 2)
        transitions.append({"from_mm_s": v_from, "to_mm_s": v_to, "a_limit_mm_s2": a_lim,
                            "kind": kind, "jerk_mm_s3": jerk})
    return {
        "rate_hz": t.rate_hz,
        "input_rate_hz": 1.0 / t.input_period_s,
        "u_ticks_per_input": t.ticks_per_input,
        "ticks_per_accel": t.ticks_per_accel,
        "transitions": transitions,
    }
