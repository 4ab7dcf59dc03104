"""One tick of the signal chain, composed once: stages 2-6 for the loop, the tools and the tests.

One cycle at tick k::

    2 command mapping       CommandMapper.map            (on the ticks with a new input sample)
      measured tip          Watchdog.observe_feedback    (the drives' feedback against the command)
    3 watchdog scaling      Watchdog.scale_targets       (drive events, input faults, stop requests)
    4 smoothing             Smoother.set_targets + step
    5 inverse kinematics    Kinematics.joint_state       (Q, Qdot = -A Xdot, Qddot)
    6 joint checks          Watchdog.check_joints        (the setpoint is sent or held)

:class:`Cycle` owns the stages' state (the command in force between input samples,
the smoother, the watchdog) and nothing else: it reads no clock, does no I/O and
never talks to CAN.  The input sample (stage 1), the drive events and the drives'
feedback come in through a :class:`CycleInput`; the setpoint for the drives (stage 7)
and the measured pose go out in the :class:`CycleResult`.  While one drive does not
follow, the setpoint is the watchdog's stop of the others on the commanded path
(:meth:`Watchdog.compensation_setpoint`), not the smoother's.  The shell (:mod:`athena_hil.shell.loop`) sends it and
records the result; :func:`tools/paper_figures.py`, the benchmark and the
watchdog tests step the same object.
"""

from __future__ import annotations

from typing import Callable, NamedTuple, Sequence

from athena_hil.config import RobotConfig
from athena_hil.core.command import CommandMapper, MappedCommand
from athena_hil.core.kinematics import JointState, Kinematics, NonFiniteInputError, UnreachableError
from athena_hil.core.smoothing import Smoother, SmootherOutput
from athena_hil.core.watchdog import HeldSetpoint, JointDecision, MeasuredPose, TargetDecision, Watchdog, WatchdogState
from athena_hil.drivers.base import AxisFeedback, DriveEvent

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
    feedback: Sequence[AxisFeedback] = ()        # the drives' latest feedback (empty: none read)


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
    measured: MeasuredPose | None = None    # the drives' latest measured joints and tip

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
        self._hold_start(start_tip_mm, start_q4_rad)
        # The IKM of the last smoother output.  At rest the smoother returns the same output
        # object tick after tick, and its IKM is reused instead of computed again (one IK +
        # A + Adot saved per resting tick).
        self._last_ikm: _Ikm | None = None
        # After a quick stop: the setpoint held and the output at rest on its tip.
        self._held_ikm: tuple[HeldSetpoint, _Ikm] | None = None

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
        measured = wd.observe_feedback(k, inp.feedback) if inp.feedback else wd.measured.latest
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
        if check.state is WatchdogState.QUICK_STOP:
            out, ikm = self._held(out, ikm)
        if probe is not None:
            probe("watchdog")
        setpoint = self._setpoint(k, out, ikm, check)
        return CycleResult(k, sampled, self.command, decision, out, ikm.joint_state, check, setpoint,
                           measured)

    def _setpoint(self, k: int, out: SmootherOutput, ikm: "_Ikm", check: JointDecision) -> Setpoint | None:
        """Stage 6's setpoint (None: held), noted with the watchdog as the drives' reference."""
        wd = self.watchdog
        if wd.measured.compensation is not None:
            held = wd.compensation_setpoint(k)
            if held is None:
                return None
            wd.hold_setpoint(held)
            return Setpoint(*held.q, 0.0, 0.0, 0.0, 0.0)
        if not check.send:
            return None
        js = ikm.joint_state
        wd.hold_setpoint(HeldSetpoint(k, (js.q1_mm, js.q2_mm, js.q3_rad, out.q4_rad),
                                      (out.x_mm, out.y_mm, out.z_mm)))
        return Setpoint(js.q1_mm, js.q2_mm, js.q3_rad, out.q4_rad,
                        js.dq1_mm_s, js.dq2_mm_s, js.dq3_rad_s, out.dq4_rad_s)

    def _hold_start(self, tip_mm: Sequence[float], q4_rad: float) -> None:
        """The drives hold the start pose before the first tick (the measured tip's first
        reference); a start tip out of reach has none (the start is refused elsewhere)."""
        x, y, z = (float(c) for c in tip_mm)
        try:
            ps = self.kin.point_state(x, y, z)
        except (UnreachableError, ValueError):
            return
        self.watchdog.hold_setpoint(HeldSetpoint(-1, (ps.q1_mm, ps.q2_mm, ps.q3_rad, float(q4_rad)),
                                                 (x, y, z)))

    def _held(self, out: SmootherOutput, ikm: _Ikm) -> tuple[SmootherOutput, _Ikm]:
        """After a quick stop the drives hold the last setpoint sent (the quick stop sends
        none): the commanded tip is its tip, at rest, not the smoother's own stop, which
        nobody executes.  Without a setpoint held (a start out of reach), the smoother's."""
        held = self.watchdog.measured.history.last
        if held is None:
            return out, ikm
        known = self._held_ikm
        if known is not None and known[0] is held:
            return known[1].output, known[1]
        x, y, z = held.tip_mm
        rest = SmootherOutput(x, y, z, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, held.q[3], 0.0, 0.0)
        try:
            ikm = _Ikm(rest, self.kin.joint_state(x, y, z, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0), None)
        except (UnreachableError, NonFiniteInputError) as exc:
            ikm = _Ikm(rest, None, exc)
        self._held_ikm = (held, ikm)
        return rest, ikm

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
