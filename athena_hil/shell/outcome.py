"""How a run ended: its outcome, the category of its stop, its first fault, its exit status.

:func:`classify` reads a finished run (a :class:`~athena_hil.shell.loop.RunResult`:
its ``events`` and ``stop_event``) and answers with an :class:`Outcome`, the
``outcome`` / ``stop_category`` / ``first_fault`` keys of ``summary.json`` and the
exit status of ``athena-hil run``.  :func:`refused` is the outcome of a start that
was refused before the first cycle.  Both are pure: no I/O, no clock.

A run ends *as asked* (exit 0) when its scenario or ``--duration`` was complete or
the operator stopped it (Ctrl-C, SIGTERM) and no fault was seen on the way; any
fault the watchdog saw (the first one is reported) makes it a fault stop, also one
that came during a controlled stop already under way.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

EXIT_OK = 0                 # ended as asked, record complete
EXIT_USAGE_ERROR = 2        # bad arguments, config, scenario, replay record or fault spec: nothing started
EXIT_FAULT_STOP = 4         # a fault stopped the robot (drive, bus, input, watchdog, overruns)
EXIT_REFUSED = 5            # the start was refused before the first cycle: nothing moved
EXIT_RECORDER_FAILURE = 6   # the record is incomplete (a recorder failure during a run also stops it)
EXIT_INTERRUPTED = 130      # Ctrl-C outside a run's control loop

#: ``athena-hil run``'s exit statuses and what each means (``--help`` and README).
RUN_EXIT_CODES: tuple[tuple[int, str], ...] = (
    (EXIT_OK, "the run ended as asked: scenario or --duration complete, or stopped by "
              "Ctrl-C/SIGTERM; no fault seen, record complete"),
    (EXIT_USAGE_ERROR, "bad arguments, config, scenario, replay record or fault spec; "
                       "nothing was started and no run directory is left"),
    (EXIT_FAULT_STOP, "a fault stopped the robot (drive, bus, input, watchdog, overruns), "
                      "or a drive could not be confirmed disabled at the end; summary.json "
                      "names the first fault and each drive not confirmed disabled"),
    (EXIT_REFUSED, "the start was refused (no input device, drives not answering or not "
                   "enabling, a measured pose outside the limits, no recorder): nothing moved"),
    (EXIT_RECORDER_FAILURE, "the record is incomplete (rows or can.log frames lost, or the "
                            "final summary.json not written); a recorder failure during the "
                            "run also made a controlled stop"),
)

COMPLETED = "completed"
OPERATOR_STOP = "operator_stop"
FAULT_STOP = "fault_stop"
REFUSED = "refused"

#: The loop's stop request at the end of the scenario or of ``--duration``.
SCENARIO_COMPLETE = "scenario complete"
#: The start of the loop's stop request when the recorder failed.
RECORDER_FAILED = "recorder failed"

# Events that report without being a fault (the watchdog logs them, nothing stops).
_INFO_KINDS = frozenset({"input_non_finite", "input_clamped", "input_stale", "input_resumed",
                         "slowdown", "slowdown_end", "stopped"})
_BUS_KINDS = frozenset({"drive_bus_off", "drive_send_error"})
_KIND_CATEGORY = {"input_fault": "input", "overruns": "overruns"}


@dataclass(frozen=True, slots=True)
class FirstFault:
    """The first fault of a run: the watchdog event that reported it."""
    kind: str
    node_id: int | None
    tick: int
    detail: str

    def as_json(self) -> dict:
        return {"kind": self.kind, "node_id": self.node_id, "tick": self.tick, "detail": self.detail}


@dataclass(frozen=True, slots=True)
class Outcome:
    """How a run ended (the summary.json keys of :meth:`as_json`) and its exit status."""
    outcome: str                   # completed / operator_stop / fault_stop / refused
    category: str                  # scenario / operator / drive / bus / input / watchdog /
                                   # overruns / recorder / loop; start: a start interrupted;
                                   # for refused: what refused
    first_fault: FirstFault | None
    record_complete: bool
    exit_code: int
    # Every drive confirmed disabled by its statusword at the end; else what was not (the
    # run's summary.json has the drives' stop report itself under "drives_stop").
    drives_disabled: bool = True
    disable_unconfirmed: str | None = None

    def as_json(self) -> dict:
        return {"outcome": self.outcome, "stop_category": self.category,
                "first_fault": None if self.first_fault is None else self.first_fault.as_json(),
                "record_complete": self.record_complete, "exit_code": self.exit_code}

    def with_disable_unconfirmed(self, detail: str) -> "Outcome":
        """The same end with a drive that could not be confirmed disabled (``detail`` names
        it and what the master did): exit 4 unless the run already exits with a fault (also
        for a start interrupted by a signal: a drive left enabled says more than the signal)."""
        code = (EXIT_FAULT_STOP if self.exit_code in (EXIT_OK, EXIT_RECORDER_FAILURE, EXIT_INTERRUPTED)
                else self.exit_code)
        return dataclasses.replace(self, drives_disabled=False, disable_unconfirmed=detail,
                                   exit_code=code)

    def with_record_incomplete(self) -> "Outcome":
        """The same end with a record found incomplete afterwards (the final summary.json
        could not be written): exit 6 unless a fault stop's 4 says more."""
        code = EXIT_RECORDER_FAILURE if self.exit_code == EXIT_OK else self.exit_code
        return dataclasses.replace(self, record_complete=False, exit_code=code)

    def describe(self) -> str:
        """One line for the printed summary."""
        text = f"{self.outcome} ({self.category})"
        f = self.first_fault
        if f is not None:
            node = f" node {f.node_id}" if f.node_id is not None else ""
            text += f"; first fault {f.kind}{node} at tick {f.tick}: {f.detail}"
        if not self.record_complete:
            text += "; record incomplete"
        if not self.drives_disabled:
            text += f"; drives NOT confirmed disabled: {self.disable_unconfirmed}"
        return f"{text}; exit {self.exit_code}"


def fault_category(kind: str, detail: str = "") -> str | None:
    """The category of the fault an event of ``kind`` reports; None if it is no fault.

    A drive event is a fault when the watchdog stops on it (a foreign frame is only
    logged); an unknown kind counts as a fault of the watchdog.
    """
    if kind in _INFO_KINDS:
        return None
    if kind == "stop_requested":
        return "recorder" if detail.startswith(RECORDER_FAILED) else None
    if kind.startswith("drive_"):
        from athena_hil.core.watchdog import StopKind, drive_reaction
        from athena_hil.drivers.base import DriveEventKind

        try:
            reaction = drive_reaction(DriveEventKind(kind[len("drive_"):]))
        except ValueError:
            reaction = StopKind.QUICK       # a kind the table does not know quick-stops
        if reaction is StopKind.NONE:
            return None
        return "bus" if kind in _BUS_KINDS else "drive"
    return _KIND_CATEGORY.get(kind, "watchdog")


def classify(result, *, record_complete: bool = True) -> Outcome:
    """The outcome of a run the loop ran: ``result`` has ``events`` (WatchdogEvents in
    order) and ``stop_event`` (the event that latched the stop, or None)."""
    first = next((ev for ev in result.events if fault_category(ev.kind, ev.detail) is not None),
                 None)
    if first is not None:
        category = fault_category(first.kind, first.detail)
        code = EXIT_RECORDER_FAILURE if category == "recorder" else EXIT_FAULT_STOP
        return Outcome(FAULT_STOP, category,
                       FirstFault(first.kind, first.node_id, first.tick, first.detail),
                       record_complete, code)
    stop = result.stop_event
    if stop is None:        # the loop ended without a latched stop
        return Outcome(FAULT_STOP, "loop", None, record_complete, EXIT_FAULT_STOP)
    code = EXIT_OK if record_complete else EXIT_RECORDER_FAILURE
    if stop.kind == "stop_requested" and stop.detail == SCENARIO_COMPLETE:
        return Outcome(COMPLETED, "scenario", None, record_complete, code)
    return Outcome(OPERATOR_STOP, "operator", None, record_complete, code)


def interrupted_start() -> Outcome:
    """The outcome of a start that SIGINT or SIGTERM interrupted before the loop's first
    cycle: an operator stop of category ``start`` (the drives disabled on the way out)."""
    return Outcome(OPERATOR_STOP, "start", None, True, EXIT_INTERRUPTED)


def refused(category: str) -> Outcome:
    """The outcome of a start refused before the first cycle by ``category`` (input,
    drive, pose, recorder)."""
    return Outcome(REFUSED, category, None, True, EXIT_REFUSED)
