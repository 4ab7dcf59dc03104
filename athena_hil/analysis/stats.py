"""Timing-jitter and input-delay statistics of a recorded run (``athena-hil stats``).

Reads ``timing.csv``, ``summary.json`` and, for real-time runs, ``can.log`` of
a run directory written by ``athena-hil run`` and gives, each with count, min,
mean, median, p99, p999 and max (a cyclictest-like table, or JSON):

- ``wake_latency_us``: ``wake_ns - deadline_ns`` of every cycle;
- ``period_jitter_us``: ``wake_ns[i] - wake_ns[i-1]`` minus the nominal period,
  for consecutive cycles only (pairs across a skipped deadline are left out
  and counted in ``period_pairs_excluded``);
- ``compute_us``: from the wake-up to the cycle's setpoint being ready:
  ``sent_ns - wake_ns`` under ``loop.send_policy: after_compute`` (input, every
  stage, the setpoint and SYNC writes; not the recording), ``compute_done_ns -
  wake_ns`` under ``deadline`` (the previous cycle's frames and rows, then input
  and every stage);
- ``sync_delay_us``: ``sent_ns - sync_deadline_ns``, from the deadline of the
  wake-up that sent the cycle's frames to its SYNC having been written: the
  wake latency and the compute under ``after_compute``, the wake latency and the
  frames' writes alone under ``deadline``;
- ``sync_jitter_us``: the interval between consecutive SYNC frames (0x080) of
  ``can.log`` minus the nominal period, in the loop's cyclic phase only (SYNCs
  from the first wake-up to the last cycle's send), between SYNCs of consecutive
  wake-ups only (others counted in ``sync_pairs_excluded``);
- ``input_delay_ms``: from each new input change (``input_change_ns`` of a
  sampled cycle that differs from the previous one) to the first RPDO frame
  that carried that cycle's setpoint: from ``can.log`` in real-time runs (the
  frames after ``compute_done_ns`` under ``after_compute``; those of the next
  wake-up's SYNC under ``deadline``), ``compute_done_ns`` (``after_compute``) or
  ``sent_ns`` (``deadline``) in stepped runs (the log's wall-clock timestamps do
  not follow a simulated clock); ``input_delay_source`` says which.

The send policy is read from ``timing.csv``: ``sync_deadline_ns`` equal to
``deadline_ns`` is ``after_compute`` (also a record without that column), the next
wake-up's deadline is ``deadline``; ``send_policy`` in the output says which.

Beside them: ``cycles``, ``overruns``, ``skipped_deadlines``,
``nominal_period_us`` and ``note2_estimate_ms``, the paper's Note 2 estimate of
d_I next to the measured delay: T_S + t_s + median compute under
``after_compute``; T_S + 2 t_s + median ``sync_delay_us`` under ``deadline`` (the
frames of a cycle wait one period for the next wake-up).

Where the drives went, beside where they were sent (``trajectory.csv`` and
``summary.json``): ``tip_deviation_mm``, the same statistics of the distance
between the drives' measured tip and the commanded tip they were following, over
the cycles with new feedback; ``final_tip_mm`` (measured), ``final_commanded_tip_mm``
and ``final_tip_offset_mm`` between them.  A run recorded without the measured
columns has them as ``null``.

A stepped run (``--fast``) has no wall clock: its wake latency, period jitter,
compute time and SYNC jitter (and so the Note 2 estimate) are **not measured**:
``null`` in the JSON, "not measured (stepped clock)" in the table, never 0.

Percentiles are nearest-rank (the smallest sample with at least p % of the
samples at or below it), so every reported figure is a measured sample; with
fewer than 1000 samples p999 is the max.  The median is the middle sample (the
mean of the two middle ones for an even count).

A record that is missing, truncated or not a run's raises
:class:`RunRecordError` with one line naming the file and the problem.  A run
killed outright keeps the summary written at its start (``"ended": false``) and
its CSV files up to the last whole line: it is analysed, with a warning, over
the cycles on record.
"""

from __future__ import annotations

import argparse
import bisect
import io
import json
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from athena_hil.shell.recorder import RecorderError, read_csv_rows

TIMING_FILE = "timing.csv"
TRAJECTORY_FILE = "trajectory.csv"
SUMMARY_FILE = "summary.json"
CAN_LOG_FILE = "can.log"
TIMING_COLUMNS = ("tick", "deadline_ns", "wake_ns", "compute_done_ns", "sent_ns", "frames_sent",
                  "input_sampled", "input_change_ns", "input_age_ns", "reports_drained")
#: The column of the send policy; a record without it sent every cycle after its compute.
SYNC_DEADLINE_COLUMN = "sync_deadline_ns"
AFTER_COMPUTE, DEADLINE = "after_compute", "deadline"     # loop.send_policy
SYNC_ID = 0x080
#: The RPDOs of the CiA 301 predefined connection set: 0x200, 0x300, 0x400, 0x500 + node id
#: 1..127.  The master sends a cycle's RPDOs together, the one with the target position first,
#: whichever RPDO a drive's layout maps it into (drives.axes[i].pdo).
RPDO_IDS = frozenset(base + node for base in (0x200, 0x300, 0x400, 0x500) for node in range(1, 128))
# can.log (candump) timestamps have 1 µs resolution; a frame may appear up to that
# much before the loop-clock instant it was written at.
LOG_RESOLUTION_NS = 1_000
PERCENTILE_METHOD = "nearest-rank (p999 = max below 1000 samples)"
MEDIAN_METHOD = "middle sample (mean of the two middle samples for an even count)"

# name -> (unit, ns per unit, table label)
RECORDS = {
    "wake_latency_us": ("us", 1e3, "wake latency"),
    "period_jitter_us": ("us", 1e3, "period jitter"),
    "compute_us": ("us", 1e3, "compute (wake->setpoint)"),
    "sync_delay_us": ("us", 1e3, "deadline->SYNC"),
    "sync_jitter_us": ("us", 1e3, "SYNC jitter (bus)"),
    "input_delay_ms": ("ms", 1e6, "input delay"),
}
STAT_KEYS = ("min", "mean", "median", "p99", "p999", "max")
NOT_MEASURED_STEPPED = "not measured (stepped clock)"
#: The records a stepped run cannot measure: they need the wall clock.
WALL_CLOCK_RECORDS = ("wake_latency_us", "period_jitter_us", "compute_us", "sync_delay_us",
                      "sync_jitter_us")


class StatsError(Exception):
    """The statistics cannot be produced; the message says why (one line)."""


class RunRecordError(StatsError):
    """A run's files are missing, truncated or foreign; the message names the file."""


# --------------------------------------------------------------------------- statistics
def percentile_nearest_rank(sorted_values: Sequence, numerator: int, denominator: int):
    """The nearest-rank percentile ``numerator/denominator`` of non-empty ascending values.

    Integer arithmetic for the rank (ceil(p * n)), so p99 of 100 samples is the 99th.
    """
    n = len(sorted_values)
    rank = max(1, -(-numerator * n // denominator))
    return sorted_values[rank - 1]


def summarise(samples_ns: Sequence[int], ns_per_unit: float) -> dict:
    """count, min, mean, median, p99, p999, max of integer-ns samples, in the unit; None when empty."""
    n = len(samples_ns)
    if n == 0:
        return {"count": 0, **{k: None for k in STAT_KEYS}}
    s = sorted(samples_ns)
    mid = n // 2
    median_ns = s[mid] if n % 2 else (s[mid - 1] + s[mid]) / 2
    return {
        "count": n,
        "min": s[0] / ns_per_unit,
        "mean": math.fsum(s) / n / ns_per_unit,
        "median": median_ns / ns_per_unit,
        "p99": percentile_nearest_rank(s, 99, 100) / ns_per_unit,
        "p999": percentile_nearest_rank(s, 999, 1000) / ns_per_unit,
        "max": s[-1] / ns_per_unit,
    }


@dataclass(frozen=True, slots=True)
class Record:
    """One quantity: its samples in integer ns and how they were obtained; ``measured``
    False when the run could not measure it (no samples, ``stats()`` None)."""
    name: str
    samples_ns: tuple[int, ...]
    source: str
    measured: bool = True

    @classmethod
    def not_measured(cls, name: str, why: str) -> "Record":
        return cls(name, (), f"{NOT_MEASURED_STEPPED}: {why}", measured=False)

    @property
    def unit(self) -> str:
        return RECORDS[self.name][0]

    @property
    def values(self) -> list[float]:
        """The samples in the record's unit."""
        scale = RECORDS[self.name][1]
        return [v / scale for v in self.samples_ns]

    def stats(self) -> dict | None:
        """count, min, ... max in the record's unit; None when not measured."""
        return summarise(self.samples_ns, RECORDS[self.name][1]) if self.measured else None


@dataclass(frozen=True)
class TimingReport:
    """The statistics of one run: the records, the scalars beside them, and warnings."""
    run_dir: Path
    records: dict[str, Record]
    scalars: dict
    warnings: tuple[str, ...]

    def as_dict(self) -> dict:
        """JSON-ready: each record's statistics under its name, the scalars, the methods."""
        out: dict = {"run_dir": str(self.run_dir)}
        for name, rec in self.records.items():
            out[name] = rec.stats()
        out.update(self.scalars)
        out["sources"] = {name: rec.source for name, rec in self.records.items()}
        out["percentile_method"] = PERCENTILE_METHOD
        out["median_method"] = MEDIAN_METHOD
        out["warnings"] = list(self.warnings)
        return out


# --------------------------------------------------------------------------- reading a run
def _number(summary: dict, key: str, path: Path, *, integer: bool = False, positive: bool = False):
    if key not in summary:
        raise RunRecordError(f"{path}: not a run summary: missing key {key!r}")
    value = summary[key]
    ok_type = int if integer else (int, float)
    if isinstance(value, bool) or not isinstance(value, ok_type) or not math.isfinite(value):
        kind = "an integer" if integer else "a finite number"
        raise RunRecordError(f"{path}: {key} = {value!r}, expected {kind}")
    if (positive and value <= 0) or value < 0:
        raise RunRecordError(f"{path}: {key} = {value!r}, expected {'> 0' if positive else '>= 0'}")
    return value


def load_summary(path: Path) -> dict:
    """The keys of summary.json the statistics need, validated."""
    path = Path(path)
    try:
        summary = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise RunRecordError(f"{path}: file not found (a run writes it when it ends; "
                             "was the run killed?)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise RunRecordError(f"{path}: cannot read: {exc}") from None
    except json.JSONDecodeError as exc:
        raise RunRecordError(f"{path}: not JSON: {exc.msg} at line {exc.lineno}") from None
    if not isinstance(summary, dict):
        raise RunRecordError(f"{path}: not a run summary: expected a JSON object")
    if summary.get("outcome") == "refused":     # athena_hil.shell.outcome.REFUSED
        raise RunRecordError(f"{path}: the run's start was refused, it ran no cycle to analyse: "
                             f"{summary.get('refused', 'no reason recorded')}")
    if summary.get("stop_category") == "start":   # athena_hil.shell.outcome.interrupted_start
        raise RunRecordError(f"{path}: the run's start was interrupted "
                             f"({summary.get('interrupted', 'by a signal')}), it ran no cycle to analyse")
    # A run writes a summary with "ended": false before its first cycle and replaces it
    # when it ends; a killed run keeps the first one, without the counts of the end.
    ended = summary.get("ended", True) is not False
    out = {
        "ended": ended,
        "rate_hz": _number(summary, "rate_hz", path, positive=True),
        "setpoint_period_s": _number(summary, "setpoint_period_s", path, positive=True),
        "input_period_s": _number(summary, "input_period_s", path, positive=True),
    }
    for key in ("cycles", "overruns", "skipped_deadlines"):
        out[key] = _number(summary, key, path, integer=True) if ended else None
    for key in ("final_tip_mm", "final_commanded_tip_mm"):
        tip = summary.get(key) if ended else None
        if tip is not None and not (isinstance(tip, list) and len(tip) == 3 and all(
                isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) for c in tip)):
            raise RunRecordError(f"{path}: {key} = {tip!r}, expected [x, y, z] (mm) or null")
        out[key] = tip
    mode = summary.get("mode")
    if not isinstance(mode, str) or not mode.endswith((" real-time", " stepped")):
        raise RunRecordError(f"{path}: mode = {mode!r}, expected e.g. 'sim real-time', "
                             "'sim stepped' or 'hardware real-time'")
    out["mode"] = mode
    out["real_time"] = mode.endswith(" real-time")
    if out["real_time"]:
        offset = summary.get("monotonic_to_wall_offset_ns")
        if isinstance(offset, bool) or not isinstance(offset, int):
            raise RunRecordError(f"{path}: monotonic_to_wall_offset_ns = {offset!r}, expected an "
                                 "integer (needed to put can.log on the loop clock)")
        out["monotonic_to_wall_offset_ns"] = offset
    return out


@dataclass(frozen=True)
class TimingRows:
    """timing.csv as integer columns (ns on the loop clock) and the send policy it shows."""
    tick: list[int]
    deadline_ns: list[int]
    wake_ns: list[int]
    compute_done_ns: list[int]
    sent_ns: list[int]
    input_sampled: list[int]
    input_change_ns: list[int]
    sync_deadline_ns: list[int]
    send_policy: str = AFTER_COMPUTE


def load_timing(path: Path, period_ns: int) -> TimingRows:
    """timing.csv, checked: integers, consecutive ticks, deadlines on the period grid, ordered times."""
    path = Path(path)
    try:
        _, rows = read_csv_rows(path, TIMING_COLUMNS)
    except RecorderError as exc:
        raise RunRecordError(str(exc)) from None
    if not rows:
        raise RunRecordError(f"{path}: no cycles recorded (an empty run)")
    names = ("tick", "deadline_ns", "wake_ns", "compute_done_ns", "sent_ns",
             "input_sampled", "input_change_ns")
    if SYNC_DEADLINE_COLUMN in rows[0]:
        names += (SYNC_DEADLINE_COLUMN,)
    cols: dict[str, list[int]] = {n: [] for n in names}
    for i, row in enumerate(rows):
        for n in names:
            text = row[n]
            try:
                cols[n].append(int(text))
            except ValueError:
                raise RunRecordError(f"{path}: line {i + 2}: {n} = {text!r}, expected an "
                                     "integer") from None
    cols.setdefault(SYNC_DEADLINE_COLUMN, cols["deadline_ns"])
    t = TimingRows(**cols, send_policy=_send_policy(path, cols))
    for i in range(len(rows)):
        line = i + 2
        d, w, c, s = t.deadline_ns[i], t.wake_ns[i], t.compute_done_ns[i], t.sent_ns[i]
        if not d <= w <= c <= s:
            raise RunRecordError(
                f"{path}: line {line}: expected deadline_ns <= wake_ns <= compute_done_ns <= "
                f"sent_ns, found {d}, {w}, {c}, {s}")
        if t.input_sampled[i] not in (0, 1):
            raise RunRecordError(f"{path}: line {line}: input_sampled = {t.input_sampled[i]}, "
                                 "expected 0 or 1")
        if i == 0:
            continue
        if t.tick[i] != t.tick[i - 1] + 1:
            raise RunRecordError(f"{path}: line {line}: tick {t.tick[i]} follows tick "
                                 f"{t.tick[i - 1]}: rows are missing or out of order")
        gap = d - t.deadline_ns[i - 1]
        if gap <= 0:
            raise RunRecordError(f"{path}: line {line}: deadline_ns {d} does not increase "
                                 f"(previous {t.deadline_ns[i - 1]})")
        if gap % period_ns:
            raise RunRecordError(
                f"{path}: line {line}: deadline gap of {gap} ns is not a multiple of the period "
                f"{period_ns} ns (setpoint_period_s of summary.json)")
    return t


def _send_policy(path: Path, cols: dict[str, list[int]]) -> str:
    """The send policy the rows show: every SYNC on the cycle's own deadline (after_compute),
    or every one on a later deadline, after the cycle's compute and before its send (deadline)."""
    own = [sd == d for sd, d in zip(cols[SYNC_DEADLINE_COLUMN], cols["deadline_ns"], strict=True)]
    if all(own):
        return AFTER_COMPUTE
    for i, (c, sd, s) in enumerate(zip(cols["compute_done_ns"], cols[SYNC_DEADLINE_COLUMN],
                                       cols["sent_ns"], strict=True)):
        if own[i] or not c <= sd <= s:
            raise RunRecordError(
                f"{path}: line {i + 2}: expected compute_done_ns <= {SYNC_DEADLINE_COLUMN} <= "
                f"sent_ns in every row (send policy deadline) or {SYNC_DEADLINE_COLUMN} = "
                f"deadline_ns in every row (after_compute), found {c}, {sd}, {s}")
    return DEADLINE


def load_bus_times(path: Path, offset_ns: int) -> tuple[list[int], list[int]]:
    """Loop-clock ns of the SYNC and of the RPDO frames of a can.log, each ascending.

    The log's wall-clock seconds (1 µs resolution) are taken to integer µs and
    moved onto CLOCK_MONOTONIC by ``offset_ns`` (summary.json's
    ``monotonic_to_wall_offset_ns``).
    """
    import can

    path = Path(path)
    if not path.is_file():
        raise RunRecordError(f"{path}: file not found (athena-hil run writes every frame of its "
                             "bus there, on simulated and real drives; expected a run directory "
                             "of athena-hil run)")
    sync_ns: list[int] = []
    rpdo_ns: list[int] = []
    frames = 0
    try:
        text = path.read_text(encoding="ascii")
        # A killed run's log may end in a cut-short line: read up to it.
        text = text[:text.rfind("\n") + 1]
        with can.CanutilsLogReader(io.StringIO(text)) as reader:
            for msg in reader:
                frames += 1
                if msg.is_error_frame or msg.is_extended_id or msg.is_remote_frame:
                    continue
                if not math.isfinite(msg.timestamp):
                    raise ValueError(f"timestamp {msg.timestamp!r}")
                t_ns = round(msg.timestamp * 1e6) * 1000 - offset_ns
                if msg.arbitration_id == SYNC_ID:
                    sync_ns.append(t_ns)
                elif msg.arbitration_id in RPDO_IDS:
                    rpdo_ns.append(t_ns)
    except (ValueError, IndexError, KeyError, UnicodeDecodeError) as exc:
        raise RunRecordError(f"{path}: not a python-can log: cannot parse the frame after "
                             f"{frames} frames: {exc}") from None
    except OSError as exc:
        raise RunRecordError(f"{path}: cannot read: {exc}") from None
    if frames == 0:
        raise RunRecordError(f"{path}: no frames logged (a real-time run logs every frame on "
                             "its bus)")
    sync_ns.sort()
    rpdo_ns.sort()
    return sync_ns, rpdo_ns


# --------------------------------------------------------------------------- analysis
@dataclass(frozen=True, slots=True)
class SendSlots:
    """The SYNCs the loop sent in its cyclic phase, in order, each with its deadline and the
    window it was written in.  A frame at loop time t belongs to the last slot that began at
    or before it (``begin_ns``).  Under the deadline policy the first slot is wake-up 0's,
    the start setpoint's, which no row records."""
    begin_ns: list[int]       # the slot begins (a later frame is not the slot before's)
    deadline_ns: list[int]    # the deadline of the wake-up that sent it
    lo_ns: list[int]          # its SYNC is written within lo_ns..hi_ns
    hi_ns: list[int]
    rows: list[int]           # the timing.csv row whose setpoint the slot carried (-1: the start)

    @classmethod
    def of(cls, t: TimingRows) -> "SendSlots":
        n = len(t.tick)
        if t.send_policy == AFTER_COMPUTE:
            return cls(t.wake_ns, t.deadline_ns, t.compute_done_ns, t.sent_ns, list(range(n)))
        # deadline: the SYNC of a row's setpoint goes out at the wake-up of sync_deadline_ns,
        # after the row's compute; wake-up 0 sent the start setpoint before row 0's compute.
        return cls([t.wake_ns[0], *t.sync_deadline_ns], [t.deadline_ns[0], *t.sync_deadline_ns],
                   [t.wake_ns[0], *t.sync_deadline_ns], [t.compute_done_ns[0], *t.sent_ns],
                   [-1, *range(n)])

    def slot_of(self, t_ns: int) -> int:
        """Index of the slot a frame at loop time ``t_ns`` belongs to (-1: before the first)."""
        return bisect.bisect_right(self.begin_ns, t_ns + LOG_RESOLUTION_NS) - 1


def _sync_jitter(t: TimingRows, sync_ns: list[int], period_ns: int) -> tuple[list[int], dict]:
    slots = SendSlots.of(t)
    first = t.wake_ns[0] - LOG_RESOLUTION_NS
    last = t.sent_ns[-1] + LOG_RESOLUTION_NS
    cyclic = [s for s in sync_ns if first <= s <= last]
    samples, excluded, outside = [], 0, 0
    prev_slot = prev_t = None
    for s in cyclic:
        i = slots.slot_of(s)
        if not slots.lo_ns[i] - LOG_RESOLUTION_NS <= s <= slots.hi_ns[i] + LOG_RESOLUTION_NS:
            outside += 1
        if prev_slot is not None:
            if i == prev_slot + 1 and slots.deadline_ns[i] - slots.deadline_ns[prev_slot] == period_ns:
                samples.append(s - prev_t - period_ns)
            else:
                excluded += 1
        prev_slot, prev_t = i, s
    return samples, {"sync_frames_cyclic": len(cyclic), "sync_frames_total": len(sync_ns),
                     "sync_pairs_excluded": excluded, "sync_outside_cycle_window": outside}


def _new_changes(t: TimingRows) -> list[int]:
    """Row indices of sampled cycles whose input_change_ns is a new change."""
    out, last = [], None
    for i, (sampled, change) in enumerate(zip(t.input_sampled, t.input_change_ns, strict=True)):
        if sampled and change >= 0:
            if change != last:
                out.append(i)
            last = change
    return out


def _input_delay(t: TimingRows, rows: list[int], rpdo_ns: list[int] | None,
                 period_ns: int) -> tuple[list[int], int]:
    """Delays (ns) from each change to the first RPDO that carried the cycle's setpoint; and
    how many had none.  after_compute: the frames after the cycle's compute, before the next
    wake-up; deadline: those of the SYNC at the wake-up of sync_deadline_ns."""
    delays, unmatched = [], 0
    deadline = t.send_policy == DEADLINE
    for i in rows:
        change = t.input_change_ns[i]
        if rpdo_ns is None:
            delays.append((t.sent_ns[i] if deadline else t.compute_done_ns[i]) - change)
            continue
        if deadline:
            lo = t.sync_deadline_ns[i] - LOG_RESOLUTION_NS
            hi = t.sent_ns[i] + LOG_RESOLUTION_NS + 1
        else:
            lo = t.compute_done_ns[i] - LOG_RESOLUTION_NS
            hi = t.wake_ns[i + 1] if i + 1 < len(t.wake_ns) else t.compute_done_ns[i] + period_ns
        j = bisect.bisect_left(rpdo_ns, lo)
        if j < len(rpdo_ns) and rpdo_ns[j] < hi:
            delays.append(rpdo_ns[j] - change)
        else:
            unmatched += 1
    return delays, unmatched


def analyse_run(run_dir: Path) -> TimingReport:
    """Read a run directory and compute every record; raises RunRecordError on a bad record."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunRecordError(f"{run_dir}: not a run directory (not found or not a directory)")
    summary = load_summary(run_dir / SUMMARY_FILE)
    period_ns = round(summary["setpoint_period_s"] * 1e9)
    t = load_timing(run_dir / TIMING_FILE, period_ns)
    warnings = _count_warnings(run_dir, summary, len(t.tick))
    wake, jitter, compute, sync_delay, deadlines = _cycle_records(t, period_ns, summary["real_time"])
    if summary["ended"] and deadlines.skipped != summary["skipped_deadlines"]:
        warnings.append(f"{run_dir / TIMING_FILE} shows {deadlines.skipped} skipped deadlines, "
                        f"{SUMMARY_FILE} counts {summary['skipped_deadlines']}")
    changes = _new_changes(t)
    scalars = {
        "mode": summary["mode"], "rate_hz": summary["rate_hz"], "cycles": len(t.tick),
        "overruns": summary["overruns"] if summary["ended"] else None,
        "skipped_deadlines": deadlines.skipped,
        "nominal_period_us": period_ns / 1e3,
        "period_pairs_excluded": deadlines.pairs_excluded,
        "send_policy": t.send_policy,
    }
    if summary["real_time"]:
        sync, delay, bus_scalars = _bus_records(run_dir, summary, t, changes, period_ns, warnings)
    else:
        sync, delay, bus_scalars = _stepped_bus_records(t, changes, period_ns)
    scalars.update(bus_scalars)
    records = {r.name: r for r in (wake, jitter, compute, sync_delay, sync, delay)}
    scalars.update(_note2(summary, t.send_policy, compute, sync_delay))
    scalars.update(_measured_tip(run_dir, summary))
    return TimingReport(run_dir, records, scalars, tuple(warnings))


def _measured_tip(run_dir: Path, summary: dict) -> dict:
    """The measured tip beside the commanded one: the deviation over the cycles with new
    feedback (trajectory.csv) and the final tips (summary.json)."""
    final, commanded = summary["final_tip_mm"], summary["final_commanded_tip_mm"]
    offset = (None if final is None or commanded is None else math.dist(final, commanded))
    out = {"final_tip_mm": final, "final_commanded_tip_mm": commanded, "final_tip_offset_mm": offset,
           "tip_deviation_mm": None}
    path = run_dir / TRAJECTORY_FILE
    if not path.exists():
        return out
    try:
        header, rows = read_csv_rows(path, ("tick",))
    except RecorderError as exc:
        raise RunRecordError(str(exc)) from None
    if "tip_deviation_mm" not in header:
        return out
    nm, last = [], None
    for i, row in enumerate(rows, start=2):
        try:
            tick, dev = int(row["feedback_tick"]), float(row["tip_deviation_mm"])
        except ValueError:
            raise RunRecordError(f"{path}: line {i}: feedback_tick {row['feedback_tick']!r}, "
                                 f"tip_deviation_mm {row['tip_deviation_mm']!r}, expected numbers") from None
        if tick != last and math.isfinite(dev):     # once per feedback SYNC
            nm.append(round(dev * 1e6))
        last = tick
    out["tip_deviation_mm"] = summarise(nm, 1e6)
    return out


def _count_warnings(run_dir: Path, summary: dict, n: int) -> list[str]:
    """A killed run is analysed with a warning; a row count that disagrees with an ended
    run's summary is an error."""
    if not summary["ended"]:
        return [f"{run_dir / SUMMARY_FILE} is the one written at start (\"ended\": false): the "
                f"run did not end (killed?); the {n} cycles on record are analysed"]
    if n != summary["cycles"]:
        raise RunRecordError(f"{run_dir / TIMING_FILE}: {n} rows, but {SUMMARY_FILE} counts "
                             f"{summary['cycles']} cycles (a truncated or foreign record)")
    return []


@dataclass(frozen=True, slots=True)
class DeadlineGaps:
    """Consecutive deadlines more than one period apart."""
    pairs_excluded: int      # cycle pairs across a skipped deadline
    skipped: int             # deadlines never served


def _cycle_records(t: TimingRows, period_ns: int,
                   real_time: bool) -> tuple[Record, Record, Record, Record, DeadlineGaps]:
    """Wake latency, period jitter, compute time and deadline-to-SYNC (wall-clock runs only)
    and the gaps."""
    jitter, pairs_excluded, skipped = [], 0, 0
    for i in range(1, len(t.tick)):
        steps = (t.deadline_ns[i] - t.deadline_ns[i - 1]) // period_ns
        if steps == 1:
            jitter.append(t.wake_ns[i] - t.wake_ns[i - 1] - period_ns)
        else:
            pairs_excluded += 1
            skipped += steps - 1
    gaps = DeadlineGaps(pairs_excluded, skipped)
    if not real_time:
        why = "the simulated clock jumps to each deadline and stands still while a cycle computes"
        return (Record.not_measured("wake_latency_us", why),
                Record.not_measured("period_jitter_us", why),
                Record.not_measured("compute_us", why),
                Record.not_measured("sync_delay_us", why), gaps)
    wake = [w - d for w, d in zip(t.wake_ns, t.deadline_ns, strict=True)]
    if t.send_policy == DEADLINE:
        ready, ready_source = t.compute_done_ns, ("timing.csv compute_done_ns - wake_ns (wake-up "
                                                  "to setpoint computed; its SYNC goes out at the "
                                                  "next wake-up)")
    else:
        ready, ready_source = t.sent_ns, "timing.csv sent_ns - wake_ns (wake-up to SYNC written)"
    compute = [c - w for c, w in zip(ready, t.wake_ns, strict=True)]
    sync_delay = [s - sd for s, sd in zip(t.sent_ns, t.sync_deadline_ns, strict=True)]
    return (Record("wake_latency_us", tuple(wake), "timing.csv wake_ns - deadline_ns"),
            Record("period_jitter_us", tuple(jitter),
                   "timing.csv consecutive wake_ns minus the nominal period, pairs across a "
                   "skipped deadline excluded"),
            Record("compute_us", tuple(compute), ready_source),
            Record("sync_delay_us", tuple(sync_delay),
                   f"timing.csv sent_ns - {SYNC_DEADLINE_COLUMN} (the deadline of the wake-up "
                   "that sent the cycle's frames, to its SYNC written)"), gaps)


def _bus_records(run_dir: Path, summary: dict, t: TimingRows, changes: list[int], period_ns: int,
                 warnings: list[str]) -> tuple[Record, Record, dict]:
    """SYNC jitter and input delay of a real-time run, from can.log on the loop clock."""
    sync_ns, rpdo_ns = load_bus_times(run_dir / CAN_LOG_FILE, summary["monotonic_to_wall_offset_ns"])
    sync, scalars = _sync_jitter(t, sync_ns, period_ns)
    if not scalars["sync_frames_cyclic"]:
        warnings.append(f"{run_dir / CAN_LOG_FILE}: no SYNC frame falls within the loop's "
                        "cycles (is monotonic_to_wall_offset_ns right?)")
    elif scalars["sync_outside_cycle_window"]:
        window = ("compute_done_ns..sent_ns" if t.send_policy == AFTER_COMPUTE
                  else f"{SYNC_DEADLINE_COLUMN}..sent_ns")
        warnings.append(f"{scalars['sync_outside_cycle_window']} SYNC frames lie outside "
                        f"their cycle's {window} (clock offset drift?)")
    delays, unmatched = _input_delay(t, changes, rpdo_ns, period_ns)
    delay_source = (f"{CAN_LOG_FILE}: first RPDO (0x201..0x57F, predefined set) frame of the cycle "
                    + ("(at or after compute_done_ns, before the next wake-up)"
                       if t.send_policy == AFTER_COMPUTE else
                       f"(sent with the SYNC of the next wake-up: at or after "
                       f"{SYNC_DEADLINE_COLUMN}, up to sent_ns)"))
    if unmatched:
        warnings.append(f"{unmatched} input changes have no RPDO frame in their cycle "
                        f"in {CAN_LOG_FILE}")
    scalars.update({"input_changes": len(changes), "input_delay_unmatched": unmatched,
                    "input_delay_source": delay_source})
    return (Record("sync_jitter_us", tuple(sync),
                   f"{CAN_LOG_FILE} SYNC (0x080) timestamps, 1 us resolution, moved onto the "
                   "loop clock by monotonic_to_wall_offset_ns"),
            Record("input_delay_ms", tuple(delays), delay_source), scalars)


def _stepped_bus_records(t: TimingRows, changes: list[int],
                         period_ns: int) -> tuple[Record, Record, dict]:
    """A stepped run: no SYNC jitter; the input delay on the simulated clock."""
    delays, unmatched = _input_delay(t, changes, None, period_ns)
    delay_source = ("timing.csv compute_done_ns (stepped run: the first RPDO is written "
                    "right after it on the simulated clock)" if t.send_policy == AFTER_COMPUTE else
                    "timing.csv sent_ns (stepped run: the first RPDO is written at the next "
                    "wake-up, at sent_ns on the simulated clock)")
    scalars = {"input_changes": len(changes), "input_delay_unmatched": unmatched,
               "input_delay_source": delay_source}
    return (Record.not_measured("sync_jitter_us", f"the wall-clock timestamps of {CAN_LOG_FILE} "
                                "do not follow the simulated clock"),
            Record("input_delay_ms", tuple(delays), delay_source), scalars)


def _note2(summary: dict, send_policy: str, compute: Record, sync_delay: Record) -> dict:
    """The paper's Note 2 estimate of d_I: T_S + t_s + the median compute time; under the
    deadline policy T_S + 2 t_s + the median deadline-to-SYNC time (the frames of a cycle
    wait for the next wake-up)."""
    if send_policy == DEADLINE:
        method = ("T_S + 2 t_s + median sync_delay_us (the paper's Note 2: d_I >= T_S; send "
                  "policy deadline: a cycle's frames go out at the next wake-up)")
        late_periods, rec = 2, sync_delay
    else:
        method = "T_S + t_s + median compute_us (the paper's Note 2: d_I >= T_S)"
        late_periods, rec = 1, compute
    if not rec.measured:
        return {"note2_estimate_ms": None,
                "note2_estimate_method": f"{method}; {rec.name} is {NOT_MEASURED_STEPPED}"}
    median_s = rec.stats()["median"] / 1e6
    return {"note2_estimate_ms": (summary["input_period_s"]
                                  + late_periods * summary["setpoint_period_s"] + median_s) * 1e3,
            "note2_estimate_method": method}


# --------------------------------------------------------------------------- output
def _fmt(value) -> str:
    return "-" if value is None else f"{value:.3f}"


def format_table(report: TimingReport) -> str:
    """A cyclictest-like table: one row per record, then the scalars and the methods."""
    s = report.scalars
    lines = [
        f"run {report.run_dir}: {s['mode']}, {s['rate_hz']:g} Hz "
        f"(nominal period {s['nominal_period_us']:.3f} us)",
        f"send policy {s['send_policy']}  cycles {s['cycles']}  overruns "
        f"{'unknown (the run did not end)' if s['overruns'] is None else s['overruns']}  skipped deadlines "
        f"{s['skipped_deadlines']}",
        f"{'record':<18} {'unit':<4} {'count':>7} " + " ".join(f"{k:>10}" for k in STAT_KEYS),
    ]
    for name, rec in report.records.items():
        st = rec.stats()
        if st is None:
            lines.append(f"{name:<18} {rec.unit:<4} {'-':>7} {NOT_MEASURED_STEPPED}")
            continue
        lines.append(f"{name:<18} {rec.unit:<4} {st['count']:>7} "
                     + " ".join(f"{_fmt(st[k]):>10}" for k in STAT_KEYS))
    d = report.records["input_delay_ms"].stats()
    note2 = s["note2_estimate_ms"]
    lines.append(f"input delay d_I: measured median {_fmt(d['median'])} ms, p99 {_fmt(d['p99'])} ms "
                 f"over {s['input_changes']} changes; Note 2 estimate "
                 + (NOT_MEASURED_STEPPED if note2 is None else f"{note2:.3f} ms")
                 + f" ({s['note2_estimate_method']})")
    lines.append(_tip_line(s))
    for name, rec in report.records.items():
        lines.append(f"  {name}: {rec.source}")
    lines.append(f"percentiles: {PERCENTILE_METHOD}; median: {MEDIAN_METHOD}")
    lines.extend(f"warning: {w}" for w in report.warnings)
    return "\n".join(lines)


def _tip_line(s: dict) -> str:
    """The measured tip beside the commanded one, in one line."""
    def tip(t) -> str:
        return "none" if t is None else "[" + ", ".join(f"{c:.4f}" for c in t) + "] mm"

    line = (f"final tip: measured {tip(s['final_tip_mm'])}, commanded {tip(s['final_commanded_tip_mm'])}"
            + ("" if s["final_tip_offset_mm"] is None else f" ({s['final_tip_offset_mm']:.4f} mm apart)"))
    d = s["tip_deviation_mm"]
    if d is None or not d["count"]:
        return line + "; measured tip deviation: not recorded"
    return (line + f"; measured tip deviation from the commanded tip over {d['count']} feedbacks: "
            f"median {d['median']:.4f}, p99 {d['p99']:.4f}, max {d['max']:.4f} mm")


def plot_histograms(report: TimingReport, path: Path) -> None:
    """Histograms of every record with log-scale counts (as cyclictest's are read), to a PNG."""
    try:
        from matplotlib.figure import Figure
    except ImportError:
        raise StatsError("--plot needs matplotlib: pip install 'athena-hil[plot]'") from None
    fig = Figure(figsize=(15, 8), layout="constrained")
    axes = fig.subplots(2, 3).ravel()
    for ax, (name, rec) in zip(axes[:len(report.records)], report.records.items(), strict=True):
        if not rec.measured:
            ax.set_title(RECORDS[name][2])
            ax.text(0.5, 0.5, NOT_MEASURED_STEPPED, ha="center", va="center", transform=ax.transAxes)
            ax.set_xticks([])
            ax.set_yticks([])
            continue
        ax.set_title(f"{RECORDS[name][2]} ({rec.stats()['count']} samples)")
        ax.set_xlabel(rec.unit)
        ax.set_ylabel("count")
        if rec.samples_ns:
            ax.hist(rec.values, bins=100, log=True)
        else:
            ax.text(0.5, 0.5, "no samples", ha="center", va="center", transform=ax.transAxes)
    for ax in axes[len(report.records):]:
        ax.axis("off")
    s = report.scalars
    fig.suptitle(f"{report.run_dir}: {s['mode']}, {s['rate_hz']:g} Hz, {s['cycles']} cycles, "
                 f"{s['overruns']} overruns")
    try:
        fig.savefig(path, dpi=100)
    except OSError as exc:
        raise StatsError(f"{path}: cannot write the plot: {exc.strerror or exc}") from None


# --------------------------------------------------------------------------- command line
def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options shared by ``athena-hil stats`` and ``tools/timing_stats.py``."""
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run directory of `athena-hil run --out`")
    p.add_argument("--json", action="store_true", help="print the records as one JSON object")
    p.add_argument("--plot", metavar="FILE.png", help="write histograms with log-scale counts")


def write_stdout(text: str) -> None:
    """Print ``text``; a reader that has gone away (``... --json | head``) ends the output,
    not the command: the rest goes to /dev/null and the exit status stays the command's."""
    try:
        print(text, flush=True)
    except BrokenPipeError:
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except (OSError, ValueError):    # stdout without a file descriptor (captured)
            pass


def run_stats(args: argparse.Namespace) -> int:
    """Print the table (or JSON) and write the plot; raises StatsError (one line) on failure."""
    report = analyse_run(Path(args.run_dir))
    if args.json:
        write_stdout(json.dumps(report.as_dict(), indent=2, allow_nan=False))
    else:
        write_stdout(format_table(report))
    if args.plot:
        plot_histograms(report, Path(args.plot))
    return 0


def main(argv: list[str] | None = None, prog: str = "timing_stats.py") -> int:
    """Entry point of ``tools/timing_stats.py``: exit 0, or 2 with a one-line error."""
    p = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n", 1)[0])
    add_arguments(p)
    args = p.parse_args(argv)
    try:
        return run_stats(args)
    except StatsError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
