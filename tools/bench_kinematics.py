#!/usr/bin/env python3
"""Time the kinematics hot path: ``Kinematics.joint_state`` (IK + A + Adot) per call.

Prints median / p99 / max in microseconds over N single calls, each timed with
time.perf_counter_ns after a warm-up, the same for ``margins``, and the array
API's throughput for a batch of tips.  Figures depend on the machine and its
load; docs/kinematics.md records a run.

    python3 tools/bench_kinematics.py [--calls 20000] [--batch 10000] [--config config/robot.yaml]
"""

from __future__ import annotations

import argparse
import gc
import statistics
import time

import numpy as np

from athena_hil.config import DEFAULT_CONFIG_PATH, load_config
from athena_hil.core.kinematics import Kinematics


def per_call_us(fn, calls: int, warmup: int = 2000) -> list[float]:
    """Wall time of each of ``calls`` calls of fn(), in microseconds (GC off while timing)."""
    for _ in range(warmup):
        fn()
    clock = time.perf_counter_ns
    out = [0] * calls
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        for i in range(calls):
            t0 = clock()
            fn()
            out[i] = clock() - t0
    finally:
        if gc_was_enabled:
            gc.enable()
    return [ns / 1000.0 for ns in out]


def summary(name: str, samples_us: list[float]) -> str:
    s = sorted(samples_us)
    p99 = s[min(len(s) - 1, int(0.99 * len(s)))]
    return (f"{name:<28} median {statistics.median(s):7.2f} us   p99 {p99:7.2f} us   "
            f"max {s[-1]:8.2f} us   ({len(s)} calls)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--calls", type=int, default=20000, help="timed single calls (>= 20000 for a p99)")
    ap.add_argument("--batch", type=int, default=10000, help="tips for the array API")
    ap.add_argument("--config", default=str(DEFAULT_CONFIG_PATH))
    args = ap.parse_args()

    cfg = load_config(args.config)
    kin = Kinematics.from_config(cfg)
    x, y, z = (float(c) for c in cfg.initial_tip_mm)
    # A Table-1-like state: 5 mm/s along x while accelerating along z.
    state = (x, y, z, 5.0, 0.0, 0.0, 0.0, 0.0, 30.0)
    tip = (x, y, z)

    print(f"tip {tip} mm, v {state[3:6]} mm/s, a {state[6:]} mm/s^2")
    print(summary("joint_state (IK + A + Adot)", per_call_us(lambda: kin.joint_state(*state), args.calls)))
    print(summary("margins", per_call_us(lambda: kin.margins(tip), args.calls)))

    rng = np.random.default_rng(0)
    tips = np.asarray(cfg.initial_tip_mm) + rng.uniform(-5.0, 5.0, (args.batch, 3))
    v = np.array(state[3:6])
    for name, fn in (("ik", lambda: kin.ik(tips)), ("jacobian", lambda: kin.jacobian(tips)),
                     ("jacobian_dot", lambda: kin.jacobian_dot(tips, v))):
        fn()
        t0 = time.perf_counter_ns()
        fn()
        dt_s = (time.perf_counter_ns() - t0) * 1e-9
        print(f"array {name:<13} {args.batch} tips in {dt_s * 1e3:7.2f} ms  "
              f"({dt_s / args.batch * 1e6:.3f} us per tip, {args.batch / dt_s / 1e6:.2f} M tips/s)")


if __name__ == "__main__":
    main()
