#!/usr/bin/env python3
"""The cost of one control cycle, per stage, over >= 10 000 cycles of the real loop.

    python3 tools/bench_cycle.py [--json] [--cycles 10000] [--config config/robot.yaml]

What runs: the real :class:`athena_hil.shell.loop.ControlLoop` stepping the core's
:class:`athena_hil.core.cycle.Cycle` with its real stages (scenario input, command
mapping, watchdog, smoother, kinematics, CiA 402 master, recorder writer process)
on a stepped clock, so no cycle sleeps.  The stages are timed through the loop's
own stage probe (``ControlLoop(probe=...)``, called after each stage with its name;
``time.perf_counter_ns``): the watchdog's own IKM calls count for the watchdog.
Per cycle:

- ``input_us``: ``inputs.sample`` (every u-th tick);
- ``poll_us``: ``drives.poll_events`` (the receive queue and the drive monitor);
- ``command_us``: ``CommandMapper.map`` and the watchdog's input hygiene (every u-th tick);
- ``watchdog_us``: ``Watchdog.scale_targets`` + ``Watchdog.check_joints``;
- ``smoothing_us``: ``Smoother.set_targets`` + ``Smoother.step``;
- ``kinematics_us``: the cycle's ``Kinematics.joint_state`` (IK + A + Adot);
- ``encode_us``: ``CiA402Drives.write`` (limits, counts, int32 checks, PDO
  packing, the drive monitor) with a bus whose ``send`` is a no-op -- the one
  stand-in, so no bus I/O is timed;
- ``record_us``: the rows built and queued (pickle) + ``Recorder.flush`` (one
  non-blocking pipe write per cycle);
- ``total_us``: wake-up to the next sleep, from a second run of the same
  sequence WITHOUT the probe (its own cost, ~0.1 us per call, is not in
  it); ``total_cpu_us`` the same cycle on the thread's CPU clock (without the time
  other processes took the core); ``total_instrumented_us`` the run with the probe.

Each with ``median`` and ``p99`` (and the rest of :func:`athena_hil.analysis.stats.summarise`).
It is run once more with a real python-can ``virtual`` bus: the master sends on
it and the in-process drive simulator answers every SYNC on its own bus (the
stepped mode of ``run --sim --fast``); the simulator's own processing is
excluded from every figure, so ``encode_us`` there is the master's write
including the virtual bus's send (python-can copies the frame for the one
receiver) and ``poll_us`` includes decoding the feedback TPDOs.

Two command sequences: ``table1`` (the paper's Table 1 scenario repeated, every
other repetition mirrored so the tip stays in the workspace) and ``boundary``
(pushing into the corner where the IKM boundary E3, q3_max, l_ins_max and
det(A) meet, sliding along it, backing off: the watchdog's slow path, its IKM
rest-point checks and gradient refreshes).  Two configurations: the one given
(default the paper's 100 Hz) and the same at 1 kHz (``--rate-hz 1000``).

Beside it: the smoother alone on the same target sequence (the targets the
watchdog fed it, per tick) against Ruckig's 3-DoF velocity-interface update
(``ruckig.InputParameter(3)``, ``control_interface = Velocity``, the same
a_max, and the smoother's stretched-transition jerk cap
STRETCH_JERK_FACTOR * a_max / dt as max_jerk): per tick, all ticks and replan
ticks (a target changed) separately, against two Ruckig references: ``ruckig``,
the update alone (``update`` + ``pass_to_input``), and ``ruckig_with_state``,
the update plus reading its new position, velocity and acceleration, which a
loop must do to use it and which ``Smoother.step`` returns.  Each gets a target
when it changes (Ruckig keeps its input parameters, the smoother its targets),
so neither is charged a hand-over on the other ticks.  Ruckig is the
optional ``bench`` extra (``pip install -e '.[bench]'``); without it that part
is left out.

Targets, reported per command sequence over the rates benched: total
compute p99 <= 100 us (wall and CPU); smoothing within 3x of Ruckig, compared
on the per-tick MEAN over all ticks and on replan ticks, against each reference
(p99 ratios are printed too).  Figures depend on the machine and its load.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import can

from athena_hil.analysis.stats import summarise
from athena_hil.config import DEFAULT_CONFIG_PATH, RobotConfig, load_config
from athena_hil.core.kinematics import Kinematics
from athena_hil.core.smoothing import STRETCH_JERK_FACTOR, Smoother
from athena_hil.drivers.master import CiA402Drives
from athena_hil.drivers.simsystem import start_simulated_system
from athena_hil.inputs.scenario import Scenario, ScenarioEvent, load_scenario
from athena_hil.inputs.sources import ScenarioInput
from athena_hil.shell.loop import ControlLoop
from athena_hil.shell.recorder import Recorder
from athena_hil.shell.records import STREAMS
from athena_hil.shell.timebase import FixedRateScheduler, SteppedClock

STAGES = ("input_us", "poll_us", "command_us", "watchdog_us", "smoothing_us", "kinematics_us",
          "encode_us", "record_us")
SEQUENCES = ("table1", "boundary")
RATES = ("config", "1khz")
TOTAL_P99_TARGET_US = 100.0
RUCKIG_RATIO_TARGET = 3.0
_clock = time.perf_counter_ns
# CPU time of this thread: what the cycle costs, without the time other processes of this
# shared machine took the core away (wall time includes that; both are reported).
_cpu_clock = time.thread_time_ns

# The corner sequence: toward +y -z (E3, q3_max, l_ins_max, det(A) within a few mm), a
# little +x, then rest, back, rest; every BOUNDARY_PERIOD_S.
BOUNDARY_PERIOD_S = 8.0
BOUNDARY_EVENTS = ((0.1, (0.3, 0.8, -0.8, 0.0)), (4.0, (0.0, 0.0, 0.0, 0.0)),
                   (4.5, (-0.3, -0.8, 0.8, 0.0)), (6.5, (0.0, 0.0, 0.0, 0.0)))


class NullBus(can.BusABC):
    """The one stand-in: a CAN bus whose ``send`` does nothing and that never receives."""

    def __init__(self):
        super().__init__(channel="null")

    def send(self, msg, timeout=None) -> None:
        pass

    def _recv_internal(self, timeout):
        return None, False


class NullBusDrives(CiA402Drives):
    """The master on the null bus, where no drive answers.  The loop's end-of-run disable
    comes after the last measured cycle and would wait out drives.state_timeout_s for a
    confirmation that cannot come, then report every node unconfirmed: it is skipped."""

    def disable(self) -> None:
        pass


# --------------------------------------------------------------------------- command sequences
def table1_sequence(cycles: int, t_s: float) -> Scenario:
    """The paper's Table 1 repeated every duration_s, mirrored on odd repetitions."""
    base = load_scenario("paper-table1")
    duration = cycles * t_s
    events, r = [], 0
    while r * base.duration_s < duration:
        sign = -1.0 if r % 2 else 1.0
        for e in base.events:
            t = r * base.duration_s + e.time_s
            if t <= duration:
                events.append(ScenarioEvent(t, tuple(sign * d + 0.0 for d in e.deflection)))
        r += 1
    return Scenario("bench-table1", "Table 1 repeated, odd repetitions mirrored", duration,
                    base.initial_tip_mm, tuple(events), "tools/bench_cycle.py")


def boundary_sequence(cycles: int, t_s: float, tip) -> Scenario:
    """Into the E3/q3_max/l_ins_max corner and back, every BOUNDARY_PERIOD_S."""
    duration = cycles * t_s
    events, r = [], 0
    while r * BOUNDARY_PERIOD_S < duration:
        for t_rel, d in BOUNDARY_EVENTS:
            t = r * BOUNDARY_PERIOD_S + t_rel
            if t <= duration:
                events.append(ScenarioEvent(t, d))
        r += 1
    return Scenario("bench-boundary", "into a boundary corner and back", duration, tuple(tip),
                    tuple(events), "tools/bench_cycle.py")


# --------------------------------------------------------------------------- instrumentation
class Probe:
    """The loop's stage probe: each call closes one stage (the time since the previous call,
    less the simulator's time in between); the clock's sleep closes a cycle."""

    def __init__(self, staged: bool):
        self.staged = staged
        self.acc = dict.fromkeys(STAGES, 0)
        self.per_cycle = {name: [] for name in STAGES}
        self.total: list[int] = []
        self.total_cpu: list[int] = []
        self.excluded_ns = 0          # simulator time inside the cycle (not ours)
        self.excluded_cpu_ns = 0
        self.targets: list[tuple] = []
        self.loop: ControlLoop | None = None
        self._last_ns = 0
        self._last_excluded_ns = 0

    def __call__(self, stage: str) -> None:
        now = _clock()
        self.acc[f"{stage}_us"] += now - self._last_ns - (self.excluded_ns - self._last_excluded_ns)
        self._last_ns, self._last_excluded_ns = now, self.excluded_ns

    def woke(self, wake_ns: int) -> None:
        self._last_ns, self._last_excluded_ns = wake_ns, self.excluded_ns

    def close_cycle(self, cycle_ns: int, cycle_cpu_ns: int) -> None:
        self.total.append(cycle_ns)
        self.total_cpu.append(cycle_cpu_ns)
        if self.staged:
            for name in STAGES:
                self.per_cycle[name].append(self.acc[name])
                self.acc[name] = 0
            # The targets the watchdog gave the smoother this cycle (for the Ruckig comparison).
            self.targets.append(tuple(self.loop.last_result.targets.targets))


class ExcludedPeer:
    """The stepped simulator as the master's peer, its service time kept out of the figures."""

    def __init__(self, peer, probe: Probe):
        self._peer = peer
        self._probe = probe

    def service(self, tick: int) -> None:
        c0 = _cpu_clock()
        t0 = _clock()
        try:
            self._peer.service(tick)
        finally:
            self._probe.excluded_ns += _clock() - t0
            self._probe.excluded_cpu_ns += _cpu_clock() - c0

    def serve_in_background(self):
        return self._peer.serve_in_background()


class BenchClock(SteppedClock):
    """A stepped clock that also measures each cycle on perf_counter_ns (minus excluded time)."""

    def __init__(self, probe: Probe):
        super().__init__(0)
        self.probe = probe
        self._wake = self._wake_cpu = None
        self._ex = self._ex_cpu = 0

    def sleep_until(self, deadline_ns: int, spin_margin_ns: int) -> int:
        t = _clock()
        c = _cpu_clock()
        p = self.probe
        if self._wake is not None:
            p.close_cycle(t - self._wake - (p.excluded_ns - self._ex),
                          c - self._wake_cpu - (p.excluded_cpu_ns - self._ex_cpu))
        out = super().sleep_until(deadline_ns, spin_margin_ns)
        self._ex, self._ex_cpu = p.excluded_ns, p.excluded_cpu_ns
        self._wake_cpu = _cpu_clock()
        self._wake = _clock()
        p.woke(self._wake)
        return out


def run_sequence(cfg: RobotConfig, scenario: Scenario, *, staged: bool, bus: str,
                 work_dir: Path) -> Probe:
    """One loop run of ``scenario``; returns the probe with per-cycle figures.  Staged: the
    loop calls the probe after each stage (the cycle's and the shell's); otherwise it runs
    without one, for the totals."""
    kin = Kinematics.from_config(cfg)
    tip = scenario.initial_tip_mm or cfg.initial_tip_mm
    q0 = (*map(float, kin.ik(tip)), 0.0)
    probe = Probe(staged)
    handle = None
    if bus == "null":
        drives = NullBusDrives(cfg, NullBus())      # never enabled: the monitor stays quiet
    else:
        drives, handle = start_simulated_system(cfg, initial_q=q0, stepped=True)
        drives.configure()
        drives.enable(0)
        drives.peer = ExcludedPeer(drives.peer, probe)   # the drives' work is not the master's
    run_dir = Path(tempfile.mkdtemp(prefix="run-", dir=work_dir))
    recorder = Recorder(run_dir, STREAMS)
    inputs = ScenarioInput(scenario, cfg.timing.setpoint_period_s)
    inputs.open(0.0)
    clock = BenchClock(probe)
    period_ns = round(cfg.timing.setpoint_period_s * 1e9)
    scheduler = FixedRateScheduler(clock, period_ns, 0, period_ns)
    inputs.set_start_time(period_ns * 1e-9)
    loop = ControlLoop(cfg, kin, inputs, drives, recorder, scheduler, start_tip_mm=tip,
                       start_q=q0, duration_ticks=round(scenario.duration_s / cfg.timing.setpoint_period_s),
                       probe=probe if staged else None)
    probe.loop = loop
    freeze = cfg.loop.realtime.enabled and cfg.loop.realtime.freeze_gc
    if freeze:                       # as athena-hil run does with loop.realtime
        gc.collect()
        gc.freeze()
        gc.disable()
    try:
        loop.run()
    finally:
        if freeze:
            gc.enable()
            gc.unfreeze()
        recorder.close()
        if handle is not None:
            handle.close()
        else:
            drives.bus.shutdown()
    return probe


# --------------------------------------------------------------------------- Ruckig beside it
def smoother_vs_ruckig(cfg: RobotConfig, targets: list[tuple], tip, passes: int) -> dict | None:
    """The smoother and Ruckig on the same per-tick target sequence (x, y, z), interleaved
    tick by tick; each from a fresh start in each of ``passes`` passes, each tick's least time
    over the passes (both get the same treatment of the shared machine's interruptions)."""
    try:
        import ruckig
    except ImportError:
        return None
    t = cfg.timing
    a_low = min(cfg.command.staircase.a_max)
    v_cap = [cfg.command.staircase.levels[-1] * 2.0] * 3
    # A new target goes to each when it changes: Ruckig keeps its input parameters, the
    # smoother its targets (set_targets with the same targets changes nothing), so neither
    # pays for a hand-over on the other ticks.  Ruckig has x, y, z; the smoother also twist.
    replan, retarget, prev, prev_all = [], [], None, None
    for tg in targets:
        v = tuple(v for v, _ in tg[:3])
        replan.append(v != prev)
        prev = v
        v_all = tuple(v for v, _ in tg)
        retarget.append(v_all != prev_all)
        prev_all = v_all
    runs = {"smoothing": [], "ruckig": [], "ruckig_with_state": []}
    for _ in range(max(2, passes)):
        otg = ruckig.Ruckig(3, t.setpoint_period_s)
        inp, out = ruckig.InputParameter(3), ruckig.OutputParameter(3)
        inp.control_interface = ruckig.ControlInterface.Velocity
        inp.current_position = list(tip)
        inp.current_velocity = [0.0] * 3
        inp.current_acceleration = [0.0] * 3
        inp.target_velocity = [0.0] * 3
        inp.target_acceleration = [0.0] * 3
        a_now = [a_low] * 3
        sm = Smoother(t, tuple(tip), q4_channel=cfg.command.twist_enabled)
        s_ns, r_ns, rs_ns = [], [], []
        gc.disable()
        try:
            for tg, changed, new_target in zip(targets, replan, retarget, strict=True):
                t0 = _clock()
                if new_target:
                    sm.set_targets(tg)
                sm.step()
                t1 = _clock()
                if changed:
                    # Ruckig needs a_max > 0: a rest target keeps the level it leaves, as the
                    # smoother does (limits set outside the timing).
                    for i in range(3):
                        if tg[i][1] > 0.0:
                            a_now[i] = tg[i][1]
                    inp.max_velocity = v_cap
                    inp.max_acceleration = list(a_now)
                    inp.max_jerk = [STRETCH_JERK_FACTOR * a / t.accel_time_s for a in a_now]
                    t2 = _clock()
                    inp.target_velocity = [v for v, _ in tg[:3]]
                else:
                    t2 = _clock()
                otg.update(inp, out)
                out.pass_to_input(inp)
                t3 = _clock()
                # What the loop needs of it: the new state as Python floats (Smoother.step
                # returns it); the update alone leaves it inside Ruckig.
                _ = (out.new_position, out.new_velocity, out.new_acceleration)
                t4 = _clock()
                s_ns.append(t1 - t0)
                r_ns.append(t3 - t2)
                rs_ns.append(t4 - t2)
        finally:
            gc.enable()
        for key, values in (("smoothing", s_ns), ("ruckig", r_ns), ("ruckig_with_state", rs_ns)):
            runs[key].append(values)
    res = {"ticks": len(targets), "replan_ticks": sum(replan), "passes": max(2, passes)}
    for key, per_pass in runs.items():
        values = _least_per_tick(per_pass)
        res[f"{key}_us"] = summarise(values, 1e3)
        res[f"{key}_replan_us"] = summarise([v for v, c in zip(values, replan, strict=True) if c], 1e3)
    res["ratio"] = {ref: _ratios(res, ref) for ref in ("ruckig", "ruckig_with_state")}
    return res


def _least_per_tick(runs: list[list[int]]) -> list[int]:
    """Each tick's least time over identical runs: the deterministic work of the tick without
    the interruptions of a shared machine, which hit a tick in one run, not in all."""
    if len({len(r) for r in runs}) != 1:
        raise RuntimeError(f"bench runs of unequal length {[len(r) for r in runs]}: not deterministic")
    return [min(values) for values in zip(*runs, strict=True)]


def _ratios(res: dict, ref: str) -> dict:
    """Smoother over the Ruckig reference ``ref``: per-tick mean and p99, all ticks and replan ticks."""
    s, r = res["smoothing_us"], res[f"{ref}_us"]
    sr, rr = res["smoothing_replan_us"], res[f"{ref}_replan_us"]
    return {"mean_all_ticks": s["mean"] / r["mean"], "p99_all_ticks": s["p99"] / r["p99"],
            "mean_replan_ticks": sr["mean"] / rr["mean"] if sr["count"] else None,
            "p99_replan_ticks": sr["p99"] / rr["p99"] if sr["count"] else None}


# --------------------------------------------------------------------------- the bench
def _stage_stats(probe: Probe) -> dict:
    return {name: summarise(probe.per_cycle[name], 1e3) for name in STAGES}


def bench_config(label: str, cfg: RobotConfig, cycles: int, work_dir: Path,
                 names: tuple[str, ...] = SEQUENCES, repeats: int = 3) -> dict:
    t = cfg.timing
    tip0 = cfg.initial_tip_mm
    sequences = {"table1": table1_sequence(cycles, t.setpoint_period_s),
                 "boundary": boundary_sequence(cycles, t.setpoint_period_s, tip0)}
    sequences = {n: sequences[n] for n in names}
    out = {"rate_hz": t.rate_hz, "setpoint_period_s": t.setpoint_period_s,
           "input_period_s": t.input_period_s, "accel_time_s": t.accel_time_s,
           "gc_frozen": cfg.loop.realtime.enabled and cfg.loop.realtime.freeze_gc,
           "sequences": {}}
    for name, sc in sequences.items():
        entry = {}
        for bus in ("null", "virtual"):
            staged = run_sequence(cfg, sc, staged=True, bus=bus, work_dir=work_dir)
            plain = [run_sequence(cfg, sc, staged=False, bus=bus, work_dir=work_dir)
                     for _ in range(repeats)]
            figures = _stage_stats(staged)
            figures["total_us"] = summarise([v for r in plain for v in r.total], 1e3)
            figures["total_cpu_us"] = summarise([v for r in plain for v in r.total_cpu], 1e3)
            figures["total_least_of_repeats_us"] = summarise(_least_per_tick([r.total for r in plain]), 1e3)
            figures["total_cpu_least_of_repeats_us"] = summarise(
                _least_per_tick([r.total_cpu for r in plain]), 1e3)
            figures["total_instrumented_us"] = summarise(staged.total, 1e3)
            entry[f"{bus}_bus"] = figures
            if bus == "null":
                entry["ruckig"] = smoother_vs_ruckig(cfg, staged.targets, sc.initial_tip_mm or tip0,
                                                     max(3, repeats))
        out["sequences"][name] = entry
    return out


def run_bench(config_path: str, cycles: int, rates: tuple[str, ...] = RATES,
              names: tuple[str, ...] = SEQUENCES, repeats: int = 3) -> dict:
    base = load_config(config_path)
    configs = {}
    if "config" in rates:
        configs[f"config {base.timing.rate_hz:g} Hz"] = base
    if "1khz" in rates:
        configs["1 kHz (--rate-hz 1000)"] = base.with_rate(1000.0)
    report = {"command": "python3 tools/bench_cycle.py " + " ".join(sys.argv[1:]),
              "config": str(base.source), "cycles_per_run": cycles, "repeats": repeats,
              "machine": {"python": platform.python_version(), "cpus": os.cpu_count(),
                          "loadavg_at_start": list(os.getloadavg()), "platform": platform.platform()},
              "encode_stand_in": "drivers: a can.BusABC whose send is a no-op (NullBus)",
              "virtual_bus": "python-can virtual bus; the stepped drive simulator answers on its "
                             "own bus, its processing excluded from the figures",
              "configs": {}}
    with tempfile.TemporaryDirectory(prefix="bench-cycle-") as tmp:
        for label, cfg in configs.items():
            report["configs"][label] = bench_config(label, cfg, cycles, Path(tmp), names, repeats)
    report["targets"] = _targets(report)
    return report


def _targets(report: dict) -> dict:
    """The targets per command sequence, over every rate benched: total p99 <= 100 us
    (null bus, wall and CPU time, each tick's least time over the repeats; the raw p99 of all
    repeats is given beside it), and the smoother within 3x of Ruckig on the per-tick mean
    (all ticks and replan ticks), against each Ruckig reference."""
    out = {"ratio_statistic": "per-tick mean over all ticks, and over replan ticks",
           "total_statistic": "p99 over ticks of each tick's least time over the repeats",
           "ruckig_references": {
               "ruckig": "update + pass_to_input",
               "ruckig_with_state": "update + pass_to_input + reading new_position, new_velocity, "
                                    "new_acceleration (what Smoother.step returns)"},
           "total_p99_le_100_us": {}, "smoothing_within_3x_ruckig": {}, "sequences": {}}
    names = dict.fromkeys(n for c in report["configs"].values() for n in c["sequences"])
    for name in names:
        seqs = [c["sequences"][name] for c in report["configs"].values() if name in c["sequences"]]
        def worst(key, seqs=seqs):
            return max(sq["null_bus"][key]["p99"] for sq in seqs)
        wall, cpu = worst("total_least_of_repeats_us"), worst("total_cpu_least_of_repeats_us")
        entry = {"total_p99_us_worst": wall, "total_cpu_p99_us_worst": cpu,
                 "total_p99_us_worst_raw": worst("total_us"),
                 "total_cpu_p99_us_worst_raw": worst("total_cpu_us")}
        out["total_p99_le_100_us"][name] = wall <= TOTAL_P99_TARGET_US and cpu <= TOTAL_P99_TARGET_US
        within = {}
        for ref in out["ruckig_references"]:
            ratios = [sq["ruckig"]["ratio"][ref] for sq in seqs if sq["ruckig"] is not None]
            if not ratios:
                continue
            mean_all = max(r["mean_all_ticks"] for r in ratios)
            replan = [r["mean_replan_ticks"] for r in ratios if r["mean_replan_ticks"] is not None]
            entry[f"over_{ref}_mean_worst"] = mean_all
            entry[f"over_{ref}_replan_mean_worst"] = max(replan, default=None)
            within[ref] = {"all_ticks": mean_all <= RUCKIG_RATIO_TARGET,
                           "replan_ticks": all(r <= RUCKIG_RATIO_TARGET for r in replan)}
        out["smoothing_within_3x_ruckig"][name] = within or None
        out["sequences"][name] = entry
    return out


def format_report(report: dict) -> str:
    lines = [f"bench_cycle: {report['cycles_per_run']} cycles per run, {report['repeats']} repeats "
             f"for the totals, config {report['config']}, "
             f"load average at start {report['machine']['loadavg_at_start'][0]:.2f}"]
    cols = STAGES + ("total_us", "total_cpu_us", "total_least_of_repeats_us",
                     "total_cpu_least_of_repeats_us", "total_instrumented_us")
    for label, c in report["configs"].items():
        for seq_name, seq in c["sequences"].items():
            for bus in ("null_bus", "virtual_bus"):
                lines.append(f"\n{label}, {seq_name}, {bus.replace('_', ' ')}   median / p99 us")
                for col in cols:
                    s = seq[bus][col]
                    lines.append(f"  {col:<24} {s['median']:8.2f} {s['p99']:8.2f}   (max {s['max']:.1f})")
            r = seq["ruckig"]
            if r is not None:
                lines.append(f"  smoother alone vs Ruckig 3-DoF velocity update, {r['ticks']} ticks "
                             f"({r['replan_ticks']} replan), mean / median / p99 us:")
                for key, lab in (("", "all ticks"), ("_replan", "replan ticks")):
                    if not r[f"smoothing{key}_us"]["count"]:
                        continue
                    cells = []
                    for name in ("smoothing", "ruckig", "ruckig_with_state"):
                        st = r[f"{name}{key}_us"]
                        cells.append(f"{name} {st['mean']:.2f} / {st['median']:.2f} / {st['p99']:.2f}")
                    lines.append(f"    {lab:<13} " + " | ".join(cells))
                for ref, ra in r["ratio"].items():
                    lines.append(f"    smoother / {ref}: mean {ra['mean_all_ticks']:.2f}x, p99 "
                                 f"{ra['p99_all_ticks']:.2f}x; replan mean "
                                 f"{ra['mean_replan_ticks'] or float('nan'):.2f}x, p99 "
                                 f"{ra['p99_replan_ticks'] or float('nan'):.2f}x")
    tg = report["targets"]
    lines.append(f"\ntargets (worst over the rates benched; ratios: {tg['ratio_statistic']}):")
    for name, entry in tg["sequences"].items():
        lines.append(f"  {name}: total p99 (least of repeats) wall {entry['total_p99_us_worst']:.1f} us, "
                     f"CPU {entry['total_cpu_p99_us_worst']:.1f} us <= {TOTAL_P99_TARGET_US:g}: "
                     f"{tg['total_p99_le_100_us'][name]} (raw p99 of all repeats: wall "
                     f"{entry['total_p99_us_worst_raw']:.1f}, CPU {entry['total_cpu_p99_us_worst_raw']:.1f}); "
                     f"smoother within {RUCKIG_RATIO_TARGET:g}x: {tg['smoothing_within_3x_ruckig'][name]}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true", help="print the report as JSON")
    ap.add_argument("--cycles", type=int, default=10000, help="cycles per run (>= 10000 for the figures)")
    ap.add_argument("--config", default=str(DEFAULT_CONFIG_PATH),
                    help="robot.yaml (default: the shipped one, the paper's values)")
    ap.add_argument("--rates", nargs="+", choices=RATES, default=list(RATES),
                    help="the config's own rate and/or the same at 1 kHz (default both)")
    ap.add_argument("--sequences", nargs="+", choices=SEQUENCES, default=list(SEQUENCES))
    ap.add_argument("--repeats", type=int, default=3,
                    help="identical runs per case for the totals (>= 1; default 3): the "
                         "least-of-repeats figures take each tick's least time over them")
    args = ap.parse_args(argv)
    if args.cycles < 1:
        ap.error("--cycles must be >= 1")
    if args.repeats < 1:
        ap.error("--repeats must be >= 1")
    report = run_bench(args.config, args.cycles, tuple(args.rates), tuple(args.sequences),
                       args.repeats)
    print(json.dumps(report, indent=2) if args.json else format_report(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
