"""Input sources behind one interface: the space mouse, a scripted scenario, a replayed run.

The loop calls :meth:`InputSource.sample` every u ticks (T_S = u * t_s) and gets
an :class:`InputSample`: the deflection (x, y, z, twist), when the input last
changed, how old the newest device report is, how many reports were consumed,
and a fault reason or None.  Device trouble never raises into the loop; it is
a ``fault`` with zero deflection.  Errors a person must fix before a run (no
HID library, no device, a corrupt replay file) raise :class:`InputError` at
construction or :meth:`~InputSource.open` time, with what to do.

Space mouse (``docs/spacemouse.md``): pyspacemouse, opened with
``AxisConvention.HID_Z_UP``; every sample drains all queued HID reports, so the
command follows the hand's newest state and never a backlog.
"""

from __future__ import annotations

import abc
import bisect
import importlib.resources
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from athena_hil.core.command import Deflection
from athena_hil.inputs.scenario import Scenario, ScenarioError, deflection_at_tick, event_ticks, load_scenario
from athena_hil.shell.recorder import RecorderError, read_csv_rows

ZERO_DEFLECTION = Deflection(0.0, 0.0, 0.0, 0.0)

INPUT_KINDS = ("spacemouse", "scenario", "replay", "sim-spacemouse")
DEFAULT_SCENARIO = "paper-table1"
REPLAY_FILE_NAME = "trajectory.csv"
REPLAY_COLUMNS = ("tick", "input_sampled", "in_x", "in_y", "in_z", "in_twist")
UDEV_RULE = Path(str(importlib.resources.files("athena_hil.drivers"))) / "udev" / "99-3dconnexion.rules"
# A device streams ~60-125 reports/s while deflected and the kernel buffers a few
# dozen; more than this in one sample means a broken device or transport, and an
# unbounded drain would stall the loop.
MAX_REPORTS_PER_SAMPLE = 100_000


class InputError(ValueError):
    """An input source cannot be used; the message says what is wrong and what to do."""


@dataclass(frozen=True)
class InputSample:
    """One input sample, taken by the loop at ``tick``.

    ``deflection`` is (x, y, z, twist), nominally in [-1, 1] but not clamped here
    (the command mapper clamps and counts).  ``change_time_s`` is the time, on the
    loop's clock, of the newest input change seen so far (None before the first).
    ``age_s`` is ``now_s`` minus the receive time of the newest device report
    (None for scripted inputs and before the first report).  ``reports_drained``
    is how many HID reports this sample consumed.  ``fault`` is None or a reason;
    with a fault the deflection is zero.  ``stale`` marks the one fault that can
    clear (no report for too long while deflected); the others are latched.
    """
    tick: int
    deflection: Deflection
    change_time_s: float | None
    age_s: float | None
    reports_drained: int
    fault: str | None
    stale: bool = False


class InputSource(abc.ABC):
    """Where the deflection comes from.  Lifecycle: ``open`` once, ``sample`` per T_S, ``close``."""

    name: str
    # Length of a scripted or recorded input in seconds; None for live input (runs until stopped).
    duration_s: float | None = None

    @abc.abstractmethod
    def open(self, start_time_s: float) -> None:
        """Acquire the source; tick 0 is at ``start_time_s`` on the loop's clock."""

    def set_start_time(self, start_time_s: float) -> None:
        """Move tick 0 to ``start_time_s``: a run opens its input before enabling the drives
        (a missing device must refuse the run before anything is powered) and learns when
        tick 0 is only after that."""
        self._start_time_s = float(start_time_s)

    @abc.abstractmethod
    def sample(self, tick: int, now_s: float) -> InputSample:
        """The input at ``tick`` (clock time ``now_s``).  Never raises for device trouble."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release the source.  Safe to call more than once."""


def _same(a: Deflection, b: Deflection) -> bool:
    """Equal deflections, NaN equal to NaN (a replayed NaN is not a change every sample)."""
    return all(x == y or (math.isnan(x) and math.isnan(y)) for x, y in zip(a, b, strict=True))


def _check_period(period_s: float) -> float:
    if isinstance(period_s, bool) or not isinstance(period_s, (int, float)) \
            or not math.isfinite(period_s) or period_s <= 0:
        raise InputError(f"period_s: found {period_s!r}, expected the setpoint period t_s > 0 s")
    return float(period_s)


class _Opened:
    """Start time holder: sampling an input that was never opened is a programming error."""

    _start_time_s: float | None = None

    def _start(self) -> float:
        if self._start_time_s is None:
            raise RuntimeError(f"{type(self).__name__}.sample() called before open()")
        return self._start_time_s


# --------------------------------------------------------------------------- scenario
class ScenarioInput(_Opened, InputSource):
    """A scripted scenario (``athena_hil.inputs.scenario``) sampled on the loop's ticks.

    The deflection at a tick is the scenario's own :func:`deflection_at_tick`.
    ``change_time_s`` is ``start_time_s`` plus ``time_s`` of the newest event,
    applied at or before the tick, whose deflection differs from the one held
    before it; an event that repeats the held deflection is not a change.  Events
    between two input samples count when the later sample is taken.  An event
    applies from its rounded tick (``event_tick``), so an event off the tick grid
    can have ``change_time_s`` up to half a period after that tick's time.
    """

    def __init__(self, scenario: Scenario, period_s: float):
        self.scenario = scenario
        self.period_s = _check_period(period_s)
        self.name = f"scenario:{scenario.name}"
        self.duration_s = scenario.duration_s
        # Effective changes as (tick, time_s); events on one tick collapse to the last, as
        # deflection_at_tick does.
        self._event_ticks = event_ticks(scenario, self.period_s)   # sampled every u ticks
        self._change_ticks: list[int] = []
        self._change_times_s: list[float] = []
        held = ZERO_DEFLECTION
        for i, (event, tick) in enumerate(zip(scenario.events, self._event_ticks, strict=True)):
            if i + 1 < len(scenario.events) and self._event_ticks[i + 1] == tick:
                continue
            if not _same(event.deflection, held):
                self._change_ticks.append(tick)
                self._change_times_s.append(event.time_s)
            held = event.deflection

    def open(self, start_time_s: float) -> None:
        self._start_time_s = float(start_time_s)

    def sample(self, tick: int, now_s: float) -> InputSample:
        start = self._start()
        i = bisect.bisect_right(self._change_ticks, tick)
        change = start + self._change_times_s[i - 1] if i else None
        deflection = Deflection(*deflection_at_tick(self.scenario, tick, self.period_s, self._event_ticks))
        return InputSample(tick, deflection, change, None, 0, None)

    def close(self) -> None:
        pass


# --------------------------------------------------------------------------- space mouse
def open_default_spacemouse() -> Any:
    """The first connected space mouse, via ``pyspacemouse.open`` (HID_Z_UP, non-blocking reads)."""
    import pyspacemouse  # lazily: scenario and replay runs need no HID library

    return pyspacemouse.open(nonblocking=True, axis_convention=pyspacemouse.AxisConvention.HID_Z_UP)


def no_device_message(exc: BaseException) -> str:
    """What to do when the space mouse cannot be opened, most likely cause first."""
    text = str(exc) or type(exc).__name__
    install = "install the HID library: sudo apt install libhidapi-hidraw0"
    plug = "plug the space mouse in (lsusb lists vendor 256f, or 046d for older models)"
    udev = (f"allow access to it: sudo cp {UDEV_RULE} /etc/udev/rules.d/ && "
            "sudo udevadm control --reload && sudo udevadm trigger, then re-plug it")
    if "HID API" in text or isinstance(exc, (ImportError, OSError, AttributeError)):
        steps = [install, plug, udev]
    elif "not found" in text or "No connected" in text:
        steps = [plug, udev, install]
    else:           # found but not openable: permissions
        steps = [udev, plug, install]
    numbered = "; ".join(f"({i}) {s}" for i, s in enumerate(steps, 1))
    return (f"cannot open the space mouse: {text}. To fix: {numbered}. "
            "See docs/spacemouse.md; without a device use --input scenario")


class SpaceMouseInput(InputSource):
    """A 3Dconnexion space mouse through pyspacemouse (``AxisConvention.HID_Z_UP``).

    Deflection = (x, y, z, yaw) of the pyspacemouse state: +x right, +y away from
    the user, +z up (pulling the cap), twist +yaw = counter-clockwise seen from
    above; each normalised by pyspacemouse (raw counts / 350).

    pyspacemouse parses one HID report per ``read()``.  Each :meth:`sample`
    therefore calls ``read()`` until no report is left (counted through
    pyspacemouse's state callback, which runs once per parsed report) and uses
    the newest state.  Reports are stamped with the ``now_s`` of the sample that
    drained them: the true arrival lies in the T_S before it.

    Faults (zero deflection, never an exception): ``"space mouse lost: ..."``
    when a read fails or the device is closed, latched (a source is opened
    once); ``"space mouse: no report for X s while deflected ..."`` when the last
    state is not zero and no report came for more than ``timeout_s``, cleared by
    the next report.  A quiet device at rest is fine: 3Dconnexion devices stop
    reporting when released.
    """

    name = "spacemouse"

    def __init__(self, timeout_s: float, device_factory: Callable[[], Any] | None = None):
        if isinstance(timeout_s, bool) or not isinstance(timeout_s, (int, float)) \
                or not math.isfinite(timeout_s) or timeout_s <= 0:
            raise InputError(f"timeout_s: found {timeout_s!r}, expected watchdog.input_timeout_s > 0 s")
        self.timeout_s = float(timeout_s)
        self._factory = device_factory or open_default_spacemouse
        self._mouse: Any = None
        self._opened = False
        self._lost: str | None = None
        self._reports = 0                       # parsed reports since open (callback count)
        self._state: Deflection = ZERO_DEFLECTION   # newest device state
        self._last_report_s: float | None = None
        self._change_time_s: float | None = None

    def open(self, start_time_s: float) -> None:
        if self._opened:
            raise RuntimeError("SpaceMouseInput.open() called twice: make a new source")
        try:
            mouse = self._factory()
        except InputError:
            raise
        except Exception as exc:   # pyspacemouse/easyhid raise RuntimeError, HIDException, ...
            raise InputError(no_device_message(exc)) from exc
        # configure() is pyspacemouse's public way to set the per-report callback (it
        # replaces any others); the count is how the drain knows a read() parsed a report.
        mouse.configure(callback=self._on_report)
        self._mouse = mouse
        self._opened = True

    def _on_report(self, _state: Any) -> None:
        self._reports += 1

    def _lose(self, reason: str) -> None:
        self._lost = f"space mouse lost: {reason}"
        self._close_device()

    def _fault(self, tick: int, now_s: float, drained: int, reason: str,
               stale: bool = False) -> InputSample:
        age = None if self._last_report_s is None else now_s - self._last_report_s
        return InputSample(tick, ZERO_DEFLECTION, self._change_time_s, age, drained, reason, stale)

    def sample(self, tick: int, now_s: float) -> InputSample:
        if not self._opened:
            raise RuntimeError("SpaceMouseInput.sample() called before open()")
        if self._lost is None and (self._mouse is None or not self._mouse.connected):
            self._lose("device closed")
        if self._lost is not None:
            return self._fault(tick, now_s, 0, self._lost)

        before = self._reports
        try:
            while True:
                n = self._reports
                state = self._mouse.read()
                if self._reports == n:
                    break
                if self._reports - before >= MAX_REPORTS_PER_SAMPLE:
                    return self._fault(
                        tick, now_s, self._reports - before,
                        f"space mouse: more than {MAX_REPORTS_PER_SAMPLE} reports queued in one "
                        "sample (device or transport faulty)")
            deflection = Deflection(float(state.x), float(state.y), float(state.z), float(state.yaw))
        except Exception as exc:    # unplugged: easyhid raises HIDException; anything else is as bad
            self._lose(f"read failed: {type(exc).__name__}: {exc}")
            return self._fault(tick, now_s, self._reports - before, self._lost)

        drained = self._reports - before
        if drained:
            self._last_report_s = now_s
        if not _same(deflection, self._state):
            self._change_time_s = now_s
        self._state = deflection
        if (not drained and self._last_report_s is not None and deflection != ZERO_DEFLECTION
                and now_s - self._last_report_s > self.timeout_s):
            silent_s = now_s - self._last_report_s
            return self._fault(tick, now_s, 0,
                               f"space mouse: no report for {silent_s:.3f} s while deflected "
                               f"(watchdog.input_timeout_s = {self.timeout_s:g} s)", stale=True)
        age = None if self._last_report_s is None else now_s - self._last_report_s
        return InputSample(tick, deflection, self._change_time_s, age, drained, None)

    def _close_device(self) -> None:
        mouse, self._mouse = self._mouse, None
        if mouse is not None:
            try:
                mouse.close()
            except Exception:   # the device is already gone; closing must not fail the stop
                pass

    def close(self) -> None:
        self._close_device()


# --------------------------------------------------------------------------- replay
# The watchdog states that end a run (a latched stop): the recording's stop starts at the first.
_LATCHED_STATES = ("STOPPING", "STOPPED", "QUICK_STOP")


@dataclass(frozen=True)
class ReplayRecord:
    """The sampled inputs of a recorded run: ticks where ``input_sampled`` was 1.

    ``stop_tick`` is the tick at which a replay asks for its stop, so that it stops where
    the recorded run did: the first row in a latched stop (``state`` STOPPING, STOPPED or
    QUICK_STOP) if that row's targets were already zero (``scale`` 0: the stop was asked
    for, or latched by an input or drive reason, before the tick's smoothing), the tick after
    it otherwise (the joint checks latched it after the smoothing, which the replay repeats
    by itself).  A record without a stopping row (a killed run, or no ``state`` column) stops
    at its last row: every row before it is repeated.
    """
    path: Path
    ticks: tuple[int, ...]
    deflections: tuple[Deflection, ...]
    last_tick: int          # last row of the file (the run's last cycle)
    stop_tick: int


def read_replay_file(path: Path, period_s: float) -> ReplayRecord:
    """Read and check a run's ``trajectory.csv`` with the recorder's strict reader
    (:func:`athena_hil.shell.recorder.read_csv_rows`); :class:`InputError` names file, line
    and problem.  A last line cut short (a killed run) is dropped."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file; expected the {REPLAY_FILE_NAME} of a run "
                         "recorded with 'athena-hil run --out DIR'")
    try:
        header, table = read_csv_rows(path, ())
    except RecorderError as exc:
        raise InputError(str(exc)) from None
    return _parse_replay(path, header, table, period_s)


def _parse_replay(path: Path, header: list[str], table: list[dict[str, str]],
                  period_s: float) -> ReplayRecord:
    """The replay record of the rows ``table`` (line numbers: one row per line after the
    header, as the recorder writes them)."""
    missing = [c for c in REPLAY_COLUMNS if c not in header]
    if missing:
        raise InputError(f"{path}: line 1: missing column(s) {', '.join(missing)} "
                         f"(found: {', '.join(header) or 'nothing'}); not a {REPLAY_FILE_NAME} "
                         "recorded by athena-hil run")
    dupes = sorted({c for c in header if header.count(c) > 1})
    if dupes:
        raise InputError(f"{path}: line 1: column(s) {', '.join(dupes)} appear more than once")
    if not table:
        raise InputError(f"{path}: no data rows after the header (the run recorded nothing)")
    ticks: list[int] = []
    deflections: list[Deflection] = []
    prev_tick: int | None = None
    stop_tick: int | None = None
    for line, row in enumerate(table, start=2):
        tick = _replay_tick(path, line, row["tick"], prev_tick)
        flag = row["input_sampled"].strip()
        if flag not in ("0", "1"):
            raise InputError(f"{path}: line {line}: column 'input_sampled': found {flag!r}, "
                             "expected 0 or 1")
        if flag == "1":
            ticks.append(tick)
            deflections.append(Deflection(*(_replay_number(path, line, name, row[name])
                                            for name in REPLAY_COLUMNS[2:])))
        else:       # not sampled on this cycle: may be left empty, else a number
            for name in REPLAY_COLUMNS[2:]:
                if row[name].strip():
                    _replay_number(path, line, name, row[name])
        if stop_tick is None and row.get("state", "").strip() in _LATCHED_STATES:
            stop_tick = tick if row.get("scale", "").strip() in ("0.0", "0") else tick + 1
        prev_tick = tick
    if not ticks:
        raise InputError(f"{path}: no row with input_sampled = 1: no input to replay")
    last_line = len(table) + 1
    if "time_s" in table[-1]:
        # A run recorded at another rate would replay its inputs at the wrong times.
        time_s = _replay_number(path, last_line, "time_s", table[-1]["time_s"])
        if not abs(time_s - prev_tick * period_s) <= period_s / 2:
            raise InputError(
                f"{path}: line {last_line}: time_s = {time_s} s at tick {prev_tick} does not match "
                f"the setpoint period t_s = {period_s} s (expected {prev_tick * period_s:.6g} s); "
                "replay with the rate the run was recorded at (--rate-hz)")
    return ReplayRecord(path, tuple(ticks), tuple(deflections), prev_tick,
                        stop_tick if stop_tick is not None else prev_tick)


def _replay_tick(path: Path, line: int, cell: str, prev_tick: int | None) -> int:
    text = cell.strip()
    try:
        tick = int(text)
    except ValueError:
        raise InputError(f"{path}: line {line}: column 'tick': found {text!r}, "
                         "expected an integer tick") from None
    if tick < 0 or (prev_tick is not None and tick <= prev_tick):
        after = f" after tick {prev_tick} on line {line - 1}" if prev_tick is not None else ""
        raise InputError(f"{path}: line {line}: column 'tick': found {tick}{after}, "
                         "expected ticks >= 0 that increase from row to row")
    return tick


def _replay_number(path: Path, line: int, name: str, cell: str) -> float:
    try:
        return float(cell.strip())
    except ValueError:
        raise InputError(f"{path}: line {line}: column '{name}': found {cell.strip()!r}, "
                         "expected a number") from None


class ReplayInput(_Opened, InputSource):
    """The deflections of a recorded run (``RUN_DIR/trajectory.csv``), for bit-exact replay.

    At a tick, the deflection of the most recent row with ``input_sampled`` = 1
    at or before it; zero before the first and after the last recorded cycle
    (nothing was recorded there: the hand is off).  ``change_time_s`` is
    ``start_time_s + tick * period_s`` of the newest sampled row whose deflection
    differs from the one before it.  ``run_dir`` may also be the CSV file itself.
    ``duration_s`` ends the replay where the recorded run's stop began
    (:attr:`ReplayRecord.stop_tick`), so the replay repeats the run to its last row,
    the stop included.
    """

    def __init__(self, run_dir: Path, period_s: float):
        self.period_s = _check_period(period_s)
        run_dir = Path(run_dir)
        path = run_dir if run_dir.is_file() else run_dir / REPLAY_FILE_NAME
        self.record = read_replay_file(path, self.period_s)
        self.name = f"replay:{path}"
        self.duration_s = self.record.stop_tick * self.period_s
        # The end of the recording is one more sample: zero, at the tick after the last cycle.
        self._ticks = list(self.record.ticks) + [self.record.last_tick + 1]
        self._deflections = list(self.record.deflections) + [ZERO_DEFLECTION]
        self._change_ticks: list[int] = []
        held = ZERO_DEFLECTION
        for tick, d in zip(self._ticks, self._deflections, strict=True):
            if not _same(d, held):
                self._change_ticks.append(tick)
            held = d

    def open(self, start_time_s: float) -> None:
        self._start_time_s = float(start_time_s)

    def sample(self, tick: int, now_s: float) -> InputSample:
        start = self._start()
        i = bisect.bisect_right(self._ticks, tick)
        deflection = self._deflections[i - 1] if i else ZERO_DEFLECTION
        j = bisect.bisect_right(self._change_ticks, tick)
        change = start + self._change_ticks[j - 1] * self.period_s if j else None
        return InputSample(tick, deflection, change, None, 0, None)

    def close(self) -> None:
        pass


# --------------------------------------------------------------------------- factory
def make_input(kind: str, *, scenario: str | None = None, cfg: Any,
               replay: str | Path | None = None,
               device_factory: Callable[[], Any] | None = None,
               hid_faults: tuple = (),
               simulated_source: Callable[..., InputSource] | None = None) -> InputSource:
    """Build the input source ``kind`` ('spacemouse' | 'scenario' | 'replay' | 'sim-spacemouse')
    from the config.

    ``scenario`` is a name under ``config/scenarios/`` or a file path (default
    :data:`DEFAULT_SCENARIO`); ``replay`` is a run directory.  The period is
    ``cfg.timing.setpoint_period_s``; the space-mouse timeout is
    ``cfg.watchdog.input_timeout_s``.  The space mouse is opened by ``open()``,
    not here.  'sim-spacemouse' plays the scenario as the HID reports of a simulated
    device through the real space-mouse path, with ``hid_faults``: the caller passes that
    source's class as ``simulated_source`` (``athena_hil.sim.hid.SimulatedSpaceMouseInput``;
    a simulation imports what it simulates, never the reverse).
    """
    if kind not in INPUT_KINDS:
        raise InputError(f"unknown input {kind!r}: expected one of {', '.join(INPUT_KINDS)}")
    if scenario is not None and kind not in ("scenario", "sim-spacemouse"):
        raise InputError(f"a scenario ({scenario!r}) was given with input {kind!r}: "
                         "a scenario only drives --input scenario or sim-spacemouse")
    if replay is not None and kind != "replay":
        raise InputError(f"a replay run ({replay}) was given with input {kind!r}: "
                         "a recorded run only drives --input replay")
    period_s = cfg.timing.setpoint_period_s
    if kind == "spacemouse":
        return SpaceMouseInput(cfg.watchdog.input_timeout_s, device_factory)
    if hid_faults and kind != "sim-spacemouse":
        raise InputError(f"space-mouse faults were given with input {kind!r}: they act on "
                         "the simulated device of --input sim-spacemouse")
    if kind in ("scenario", "sim-spacemouse"):
        try:
            script = load_scenario(scenario or DEFAULT_SCENARIO)
        except ScenarioError as exc:
            raise InputError(str(exc)) from None
        if kind == "scenario":
            return ScenarioInput(script, period_s)
        if simulated_source is None:
            raise InputError("input 'sim-spacemouse' needs the simulated device's source "
                             "(athena_hil.sim.hid.SimulatedSpaceMouseInput) from its caller")
        return simulated_source(script, period_s=period_s,
                                timeout_s=cfg.watchdog.input_timeout_s, faults=hid_faults)
    if replay is None:
        raise InputError(f"input 'replay' needs the directory of a recorded run "
                         f"(the one holding {REPLAY_FILE_NAME})")
    return ReplayInput(Path(replay), period_s)


