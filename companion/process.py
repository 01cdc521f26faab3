"""The companion process: EKF + NDOB (or PID) flying an autopilot over MAVLink.

:class:`Companion` is fully configured at construction and owns one
:class:`~companion.mavlink.link.CompanionLink`. Each :meth:`Companion.step` (250 Hz):

1. ``link.poll(now)``: heartbeat out, streams requested, samples decoded;
2. the EKF (:func:`~companion.estimation.ekf.ekf_step`) on the new ATTITUDE /
   LOCAL_POSITION_NED / HIGHRES_IMU samples;
3. the :class:`~companion.mavlink.offboard.OffboardMachine` (OFFBOARD, arm, climb to the
   helix's start, fly, hand back);
4. for its Setpoint, per ``mode``:

   * ``position``: SET_POSITION_TARGET_LOCAL_NED (the autopilot's cascade flies it);
   * ``attitude``: the NDOB position loop in the companion (observer fed the last thrust along
     the *measured* body z axis), η_d → quaternion, thrust normalised with MPC_THR_HOVER →
     SET_ATTITUDE_TARGET (the autopilot's attitude loop inside); ``pid``: PX4-style cascade's
     attitude and thrust setpoint instead;
   * ``motors``: the whole cascade and allocation → SET_ACTUATOR_CONTROL_TARGET (plant only).

**Clocks.** ``now_s`` is the companion's clock (monotonic in :meth:`run`, simulation time in
lockstep tests). The samples carry the autopilot's boot time; the EKF runs in that clock at
``now_s + offset``, ``offset = max(sample.time_s − arrival now_s)`` over all samples (the
offset seen with the least latency), never before the filter's own time.

**Trajectory.** The paper's helix (a_x 2 m, a_y 1 m, ω π/2 rad/s, climb 0.5 m/s) placed when
the first estimate exists: its start (t = 0) is ``climb_m`` above the vehicle's position.
"""

from __future__ import annotations

import argparse
import math
import select
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as M

from companion.airframe import allocator, load_airframe, motor_model, vehicle_model
from companion.control.ndob import (
    NdobController,
    NdobGains,
    position_init,
    position_step,
    thrust_vector_to_attitude,
)
from companion.control.pid import PidController, PidGains, PidState, pid_cascade_step
from companion.estimation.ekf import EkfConfig, EkfState, ekf_init, ekf_step
from companion.geometry import euler_to_quat, euler_to_rotation
from companion.mavlink.link import CompanionLink, companion_connection
from companion.mavlink.offboard import (
    OffboardConfig,
    OffboardInputs,
    OffboardMachine,
    OffboardState,
    Phase,
    SendCommand,
    Setpoint,
    SetpointKind,
    Status,
)
from companion.mavlink.profile import Mode, Px4Profile
from companion.params import ConfigError
from companion.trajectory import Helix
from companion.types import AttitudeSample, ImuSample, PositionSample, StateEstimate
from mavlink_bridge.params import ParamServer, ParamTable
from mavlink_bridge.transport import Transport, TransportError, open_transport

MODES = ("motors", "attitude", "position")
CONTROLLERS = ("ndob", "pid")
CONTROL_DT_S = 0.004  # 250 Hz
_ACTIVE = (SetpointKind.GOTO, SetpointKind.TRAJECTORY)


@dataclass(frozen=True, slots=True)
class CompanionConfig:
    """What the companion flies and how (times in s, lengths in m)."""

    mode: str = "motors"  # motors | attitude | position
    controller: str = "ndob"  # ndob | pid
    airframe: str = "octo_x"
    duration_s: float | None = None  # FLY this long (None: until stopped)
    handback: Mode = Mode.HOLD
    climb_m: float = 2.0  # the helix starts this far above the first estimate
    helix_amp_x_m: float = 2.0
    helix_amp_y_m: float = 1.0
    helix_omega_rad_s: float = math.pi / 2.0
    helix_climb_m_s: float = 0.5
    dt_s: float = CONTROL_DT_S

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"CompanionConfig.mode = {self.mode!r}: one of {', '.join(MODES)}")
        if self.controller not in CONTROLLERS:
            raise ConfigError(f"CompanionConfig.controller = {self.controller!r}: one of "
                              f"{', '.join(CONTROLLERS)}")
        if not (math.isfinite(self.dt_s) and 1e-4 <= self.dt_s <= 0.1):
            raise ConfigError(f"CompanionConfig.dt_s = {self.dt_s!r}: must be in [1e-4, 0.1] s")
        if not (math.isfinite(self.climb_m) and 0.0 <= self.climb_m <= 50.0):
            raise ConfigError(f"CompanionConfig.climb_m = {self.climb_m!r}: must be in [0, 50]")


class Companion:
    """One companion on one transport (module docstring). ``clock`` stamps received messages
    (default monotonic; the simulation clock in lockstep); ``log`` gets one-line strings."""

    def __init__(self, transport: Transport, config: CompanionConfig = CompanionConfig(), *,
                 clock: Callable[[], float] | None = None,
                 log: Callable[[str], None] | None = None) -> None:
        self.config = config
        self._log = log or (lambda s: print(s, file=sys.stderr, flush=True))
        self.link = CompanionLink(companion_connection(transport, clock=clock), log=self._log)
        self.airframe = load_airframe(config.airframe)
        self.vehicle = vehicle_model(self.airframe)
        self.profile = Px4Profile.for_airframe(self.airframe)
        self.ekf_config = EkfConfig()
        self.ndob_gains = NdobGains()
        self.pid_gains = PidGains()
        alloc = allocator(self.airframe, "rotors")
        self.ndob = NdobController(self.ndob_gains, self.vehicle, alloc,
                                   motor_model(self.airframe, "rotors"), config.dt_s)
        self.pid = PidController(self.pid_gains, self.vehicle, alloc)
        self._alloc = alloc
        # The controller gains are parameters of the companion component, so a ground station
        # (through the bridge) reads and tunes them live, within their declared bounds.
        conn = self.link.conn
        self.params = ParamServer(ParamTable((self.ndob_gains, self.pid_gains)),
                                  sysid=conn.system_id, compid=conn.component_id)
        self.machine: OffboardMachine | None = None  # built once the first estimate exists
        self.state: OffboardState | None = None
        self.ekf: EkfState | None = None
        self.estimate: StateEstimate | None = None
        self.reference: Setpoint | None = None  # the last setpoint streamed
        self.stop_requested = False
        self.steps = 0
        self.statuses: list[str] = []
        self._ctrl: object | None = None  # controller state while active (GOTO/FLY/HANDBACK)
        self._thrust_prev_n = self.vehicle.mass_kg * 9.81  # attitude mode: last thrust sent
        self._offset_s = -math.inf  # autopilot clock − companion clock (least latency)
        self._att: AttitudeSample | None = None
        self._pos: PositionSample | None = None
        self._imu: ImuSample | None = None
        self._params_requested = False
        self._started_s = math.nan

    # -- state -----------------------------------------------------------------------------

    @property
    def phase(self) -> Phase:
        return Phase.CONNECTING if self.state is None else self.state.phase

    @property
    def finished(self) -> bool:
        return self.phase.terminal

    # -- the step --------------------------------------------------------------------------

    def step(self, now_s: float) -> None:
        """One control step at ``now_s`` (companion clock, s)."""
        if self._started_s != self._started_s:
            self._started_s = now_s
        link = self.link
        if not self._params_requested:
            link.request_params(self.profile.required_params, now_s)
            self._params_requested = True
        u = link.poll(now_s)
        for pv in u.param_values:
            if pv.name in self.profile.required_params:
                self.profile = self.profile.with_param(pv.name, float(pv.value))
        self._serve_params(u.messages, now_s)
        self._estimate(u.samples, now_s)
        if self.machine is None:
            if self.estimate is None:
                if now_s - self._started_s > 30.0 and self.state is None:
                    self._log("companion: no estimate after 30 s")
                return
            self._build_machine(self.estimate)
        assert self.machine is not None and self.state is not None
        ap = u.autopilot
        inp = OffboardInputs(
            heartbeat_fresh=u.heartbeat_fresh, armed=ap.armed if ap else False,
            mode=self.profile.decode_mode(ap.base_mode, ap.custom_mode) if ap else None,
            estimate=self.estimate, samples_fresh=u.samples_fresh,
            link_ready=u.streams_ready and self.profile.ready, acks=u.acks,
            stop_requested=self.stop_requested,
            autopilot_error=self.profile.check_autopilot(ap.autopilot) if ap else None)
        self.state, actions = self.machine.step(self.state, inp, now_s)
        for act in actions:
            if isinstance(act, Setpoint):
                self._setpoint(act, now_s)
            elif isinstance(act, SendCommand):
                link.send_command_long(act.command, act.confirmation)
            elif isinstance(act, Status):
                self.statuses.append(act.text)
                link.send(M.MAVLink_statustext_message(act.severity, act.text.encode(), 0, 0))
                self._log(f"companion: {act.text}")
        self.steps += 1

    def _serve_params(self, messages: tuple, now_s: float) -> None:
        """PARAM_* addressed to this component; a change takes effect at the next step (the
        controllers are rebuilt with the new gains and keep their state)."""
        out: list = []
        for msg in messages:
            if msg.get_type().startswith("PARAM_"):
                res = self.params.process(msg, now_s)
                out.extend(res.messages)
                if res.error:
                    self._log(f"companion: {res.error}")
                    out.append(M.MAVLink_statustext_message(
                        4, res.error.encode()[:50], 0, 0))
                if res.changed:
                    self._apply_gains(self.params.table)
        out.extend(self.params.poll(now_s))
        for m in out:
            self.link.send(m)

    def _apply_gains(self, table: ParamTable) -> None:
        self.ndob_gains = table.group(NdobGains)
        self.pid_gains = table.group(PidGains)
        self.ndob = NdobController(self.ndob_gains, self.vehicle, self._alloc,
                                   motor_model(self.airframe, "rotors"), self.config.dt_s)
        self.pid = PidController(self.pid_gains, self.vehicle, self._alloc)

    def _estimate(self, samples: tuple, now_s: float) -> None:
        for s in samples:
            self._offset_s = max(self._offset_s, s.time_s - now_s)
            if isinstance(s, AttitudeSample):
                self._att = s
            elif isinstance(s, PositionSample):
                self._pos = s
            else:
                self._imu = s
        if self.ekf is None:
            if self._att is None or self._pos is None:
                return
            self.ekf = ekf_init(self.ekf_config, self._att, self._pos, self._imu)
            samples = ()
        t = max(now_s + self._offset_s, self.ekf.time_s)
        self.ekf, self.estimate = ekf_step(self.ekf, samples, t, self.ekf_config)

    def _build_machine(self, est: StateEstimate) -> None:
        c = self.config
        p = est.pos_ned_m
        # helix start (t = 0) at origin + [a_x, 0, 0]: put it climb_m above the vehicle
        origin = (float(p[0]) - c.helix_amp_x_m, float(p[1]), float(p[2]) - c.climb_m)
        helix = Helix(origin, c.helix_amp_x_m, c.helix_amp_y_m, c.helix_omega_rad_s,
                      c.helix_climb_m_s, float(est.euler_rad[2]))
        self.trajectory = helix
        self.machine = OffboardMachine(OffboardConfig(self.profile, helix,
                                                      duration_s=c.duration_s,
                                                      handback=c.handback))
        self.state = self.machine.init()

    # -- setpoints ---------------------------------------------------------------------------

    def _setpoint(self, sp: Setpoint, now_s: float) -> None:
        self.reference = sp
        link, c, est = self.link, self.config, self.estimate
        tgt = link.target
        if c.mode == "position" or est is None:
            link.send_setpoint(self.profile.position_setpoint(
                sp.reference, target=tgt, time_boot_ms=link.time_boot_ms(now_s)))
            return
        # the controllers run (and integrate) only once armed and on the way; before that
        # they are held at their initial state on the current estimate
        active = sp.kind in _ACTIVE or (sp.kind is SetpointKind.HOLD and self._ctrl is not None)
        ap = link.autopilot
        if not (active and ap is not None and ap.armed):
            self._ctrl = None
        dt = c.dt_s
        if c.mode == "motors":
            ctl = self.ndob if c.controller == "ndob" else self.pid
            st = self._ctrl if self._ctrl is not None else ctl.init(est)
            st, out = ctl.step(st, est, sp.reference, dt)  # type: ignore[arg-type]
            self._ctrl = st if link.autopilot is not None and link.autopilot.armed else None
            link.send_setpoint(self.profile.motor_setpoint(
                out.command.rotor_omega_rad_s, target=tgt, time_usec=link.time_usec(now_s)))
            return
        # attitude mode
        if c.controller == "ndob":
            st = self._ctrl if self._ctrl is not None else position_init(
                self.ndob_gains, est, self.vehicle)
            u_applied = self._thrust_prev_n * euler_to_rotation(est.euler_rad)[:, 2]
            st, out = position_step(st, est, sp.reference, u_applied, dt, self.ndob_gains,
                                    self.vehicle)
            thrust_n, euler_d = thrust_vector_to_attitude(out.u_ned_n, sp.reference.yaw_rad)
            q = euler_to_quat(euler_d)
        else:
            st = self._ctrl if self._ctrl is not None else PidState()
            st, pout = pid_cascade_step(st, est, sp.reference, dt, self.pid_gains,
                                        self.vehicle)
            thrust_n, q = pout.thrust_n, pout.q_sp_wxyz
        self._ctrl = st if ap is not None and ap.armed else None
        # what the autopilot will make of it: the normalised thrust, clipped to [0, 1]
        self._thrust_prev_n = self.profile.thrust_n(self.profile.thrust_norm(thrust_n))
        link.send_setpoint(self.profile.attitude_setpoint(
            q, thrust_n, target=tgt, time_boot_ms=link.time_boot_ms(now_s)))

    # -- real time ---------------------------------------------------------------------------

    def request_stop(self) -> None:
        """Hand back (or abort before OFFBOARD) at the next step."""
        self.stop_requested = True

    def run(self, *, stop: Callable[[], bool] = lambda: False, timeout_s: float | None = None,
            clock: Callable[[], float] = time.monotonic) -> Phase:
        """Step at 1/dt on ``clock`` until DONE or ABORTED; ``stop()`` true → hand back.
        Waits on the transport's descriptors between ticks. ``timeout_s`` (from the start):
        stop requested, then 10 s more for the handback. Returns the final phase."""
        dt = self.config.dt_s
        t0 = clock()
        nxt = t0
        late = 0
        while not self.finished:
            now = clock()
            if now < nxt:
                fds = self.link.conn.transport.filenos()
                if fds:
                    select.select(fds, [], [], nxt - now)
                else:
                    time.sleep(nxt - now)
                continue
            if now - nxt > dt:
                late += 1
            if not self.stop_requested and (stop() or (timeout_s is not None
                                                         and now - t0 > timeout_s)):
                self.request_stop()
            if self.stop_requested and self.machine is None:
                break  # nothing flown, nothing to hand back
            if timeout_s is not None and now - t0 > timeout_s + 10.0:
                self._log("companion: handback did not finish")
                break
            self.step(now)
            nxt += dt
            if nxt < now - 10 * dt:  # far behind (suspended?): resynchronise
                nxt = now + dt
        if late:
            self._log(f"companion: {late} of {self.steps} steps late by more than {dt:g} s")
        return self.phase


# ------------------------------------------------------------------------------------------
# CLI
# ------------------------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="companion", description=(
        "Fly the paper's helix in OFFBOARD over MAVLink: EKF + NDOB (or PID) on the companion."))
    p.add_argument("--connect", required=True, metavar="URL",
                   help="autopilot link, e.g. udpin://127.0.0.1:14030 (sitl-plant --onboard)")
    p.add_argument("--mode", choices=MODES, default="motors")
    p.add_argument("--controller", choices=CONTROLLERS, default="ndob")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="fly the helix S seconds, then hand back (default: until Ctrl-C)")
    p.add_argument("--handback", choices=("hold", "land"), default="hold")
    p.add_argument("--airframe", default="octo_x")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        cfg = CompanionConfig(mode=args.mode, controller=args.controller,
                              airframe=args.airframe, duration_s=args.duration,
                              handback=Mode.HOLD if args.handback == "hold" else Mode.LAND)
        if cfg.duration_s is not None and not (math.isfinite(cfg.duration_s)
                                               and cfg.duration_s > 0.0):
            raise ConfigError(f"--duration {cfg.duration_s!r}: must be > 0 s")
        transport = open_transport(args.connect)
    except (ConfigError, TransportError, ValueError) as exc:
        print(f"companion: {exc}", file=sys.stderr)
        return 2
    flag = {"stop": False}

    def _stop(signum: int, _frame: object) -> None:
        flag["stop"] = True

    old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        comp = Companion(transport, cfg)
        comp._log(f"companion: {args.connect}, mode {cfg.mode}, controller {cfg.controller}")
        phase = comp.run(stop=lambda: flag["stop"])
    finally:
        transport.close()
        for s, h in old.items():
            signal.signal(s, h)
    reason = comp.state.reason if comp.state is not None else "not connected"
    comp._log(f"companion: {phase.value}" + (f" ({reason})" if reason else ""))
    if phase is Phase.DONE or (flag["stop"] and (comp.machine is None or reason == "stopped")):
        return 0
    return 1


if __name__ == "__main__":
    sys.exit(main())
