"""One tick of the signal chain, composed once: stages 2-6 for the loop, the tools and the tests.

One cycle at tick k::

    2 command mapping       CommandMapper.map            (on the ticks with a new input sample)
    3 watchdog scaling      Watchdog.scale_targets       (drive events, input faults, stop requests)
    4 smoothing             Smoother.set_targets + step
    5 inverse kinematics    Kinematics.joint_state       (Q, Qdot = -A Xdot, Qddot)
    6 joint checks          Watchdog.check_joints        (the setpoint is sent or held)

:class:`Cycle` owns the stages' state (the command in force between input samples,
the smoother, the watchdog) and nothing else: it reads no clock, does no I/O and
never talks to CAN.  The input sample (stage 1) and the drive events come in
through a :class:`CycleInput`; the setpoint for the drives (stage 7) goes out in
the :class:`CycleResult`.  The shell (:mod:`athena_hil.shell.loop`) sends it and
records the result; :func:`tools/paper_figures.py`, the benchmark and the
watchdog tests step the same object.
"""

from __future__ import annotations

from typing import Callable, NamedTuple, Sequence

from athena_hil.config import RobotConfig
from athena_hil.core.command import CommandMapper, MappedCommand
from athena_hil.core.kinematics import JointState, Kinematics, NonFiniteInputError, UnreachableError
from athena_hil.core.smoothing import Smoother, SmootherOutput
from athena_hil.core.watchdog import JointDecision, TargetDecision, Watchdog, WatchdogState
from athena_hil.drivers.base import DriveEvent

#: A stage probe: called with a stage's name right after that stage ran (the benchmark
#: times the stages with it; None in operation).
StageProbe = Callable[[str], None]

NEUTRAL_DEFLECTION = (0.0, 0.0, 0.0, 0.0)


class CycleInput(NamedTuple):
    """What one tick gets from the shell."""
    tick: int
    deflection: Sequence[float] | None = None   # a new input sample's deflection; None: the command holds
    input_fault: str | None = None               # the input source's fault (latches a controlled stop)
    input_stale: bool = False                    # the input is stale: targets 0 until fresh neutral input
    drive_events: Sequence[DriveEvent] = ()      # what the drives reported since the last tick
    overruns_in_a_row: int = 0                   # the scheduler's count of consecutive overruns
    stop_request: str | None = None              # operator, end of the scenario, recorder failure


class Setpoint(NamedTuple):
    """The joint setpoint of one tick: positions and their velocities (feed-forward)."""
    q1_mm: float
    q2_mm: float
    q3_rad: float
    q4_rad: float
    dq1_mm_s: float
    dq2_mm_s: float
    dq3_rad_s: float
    dq4_rad_s: float

    @property
    def q(self) -> tuple[float, float, float, float]:
        return (self.q1_mm, self.q2_mm, self.q3_rad, self.q4_rad)

    @property
    def dq(self) -> tuple[float, float, float, float]:
        return (self.dq1_mm_s, self.dq2_mm_s, self.dq3_rad_s, self.dq4_rad_s)


class CycleResult(NamedTuple):
    """What one tick decided.  ``setpoint`` is None when the joint checks hold it (never sent)."""
    tick: int
    sampled: bool                       # a new input sample was mapped this tick
    command: MappedCommand              # the command in force
    targets: TargetDecision             # stage 3: the smoother's targets, the speed scale
    output: SmootherOutput              # stage 4: the smoothed tip and q4 channel
    joint_state: JointState | None      # stage 5: None where the IKM failed
    joints: JointDecision               # stage 6: send or hold, the watchdog's state
    setpoint: Setpoint | None

    @property
    def state(self) -> WatchdogState:
        return self.joints.state


class _Ikm(NamedTuple):
    """The IKM of one smoother output (or why there is none)."""
    output: SmootherOutput
    joint_state: JointState | None
    error: Exception | None


class Cycle:
    """Stages 2-6 of the chain for one run, stepped one tick at a time.

    ``start_tip_mm`` and ``start_q4_rad`` are where the smoother starts (at rest): the
    bumpless start.  ``watchdog`` may be given to share one built elsewhere (it is the
    run's only watchdog either way).
    """

    def __init__(self, cfg: RobotConfig, kinematics: Kinematics, start_tip_mm: Sequence[float],
                 start_q4_rad: float = 0.0, *, watchdog: Watchdog | None = None):
        self.cfg = cfg
        self.kin = kinematics
        self.mapper = CommandMapper(cfg.command)
        self.smoother = Smoother(cfg.timing, (*start_tip_mm, start_q4_rad),
                                 q4_channel=cfg.command.twist_enabled)
        self.watchdog = watchdog if watchdog is not None else Watchdog(cfg, kinematics)
        self.command: MappedCommand = self.mapper.map(NEUTRAL_DEFLECTION)
        # The IKM of the last smoother output.  At rest the smoother returns the same output
        # object tick after tick, and its IKM is reused instead of computed again (one IK +
        # A + Adot saved per resting tick).
        self._last_ikm: _Ikm | None = None

    def step(self, inp: CycleInput, probe: StageProbe | None = None) -> CycleResult:
        """Run stages 2-6 for tick ``inp.tick``."""
        k = inp.tick
        wd = self.watchdog
        sampled = inp.deflection is not None
        if sampled:
            self.command = self.mapper.map(inp.deflection)
            wd.input_hygiene(k, self.command)
        if inp.stop_request is not None:
            wd.request_stop(k, inp.stop_request)
        if probe is not None:
            probe("command")
        decision = wd.scale_targets(
            k, self.smoother, self.command,
            input_fault=None if inp.input_stale else inp.input_fault,
            input_stale=inp.input_stale, drive_events=inp.drive_events,
            overruns_in_a_row=inp.overruns_in_a_row)
        if probe is not None:
            probe("watchdog")
        self.smoother.set_targets(decision.targets)
        out = self.smoother.step()
        if probe is not None:
            probe("smoothing")
        ikm = self._ikm(out)
        if probe is not None:
            probe("kinematics")
        check = wd.check_joints(k, out, ikm.joint_state, ikm.error)
        if probe is not None:
            probe("watchdog")
        setpoint = None
        if check.send:
            js = ikm.joint_state
            setpoint = Setpoint(js.q1_mm, js.q2_mm, js.q3_rad, out.q4_rad,
                                js.dq1_mm_s, js.dq2_mm_s, js.dq3_rad_s, out.dq4_rad_s)
        return CycleResult(k, sampled, self.command, decision, out, ikm.joint_state, check, setpoint)

    def _ikm(self, out: SmootherOutput) -> _Ikm:
        last = self._last_ikm
        if last is not None and last.output is out:
            return last
        try:
            ikm = _Ikm(out, self.kin.joint_state(out.x_mm, out.y_mm, out.z_mm, out.vx_mm_s,
                                                 out.vy_mm_s, out.vz_mm_s, out.ax_mm_s2,
                                                 out.ay_mm_s2, out.az_mm_s2), None)
        except (UnreachableError, NonFiniteInputError) as exc:
            ikm = _Ikm(out, None, exc)
        self._last_ikm = ikm
        return ikm

    def refused(self, tick: int, detail: str) -> None:
        """The drives refused this tick's setpoint (nothing was sent): the watchdog quick-stops."""
        self.watchdog.refused(tick, detail)
