"""Robot-controller simulator, sans-I/O: the Sunrise controller's side of an FRI session, in the
FRI version of its config (1.15, 2.5 or 2.7: ``SimConfig.version``).

    sim = ControllerSim(SimConfig(send_period_ms=5), gravity=model.gravity)
    sim.open_session(now)                  # the robot application: FRISession created
    data = sim.tick(now)                   # every send period: the monitoring datagram or None
    sim.receive_datagram(reply, now)       # a command from the client
    sim.start_overlay(now)                 # the application starts the FRI overlay motion

Per cycle it does the spec's duties (section 5.4): a monitoring message with every field (header,
robotInfo with 7 drive states, all five joint arrays + timestamp, connectionInfo with
sendPeriod and receiveMultiplier, ipoData with the IPO position in both commanding states);
every command is validated (id, reflected counter of a recent monitoring message, the fields the
state and mode require, 7 joints, position and velocity limits); a limit violation in
COMMANDING_ACTIVE triggers a simulated safety stop (``safetyState`` SAFETY_STOP_LEVEL_0, drives
OFF, overlay aborted) that stays until :meth:`acknowledge`.

State machine (our reading of section 5.3; timings and fallbacks are assumptions):

    (closed) --open_session--> MONITORING_WAIT <--quality<GOOD-- MONITORING_READY
    MONITORING_WAIT --quality>=GOOD--> MONITORING_READY
    MONITORING_READY --overlay requested--> COMMANDING_WAIT
    COMMANDING_WAIT --``wait_cycles`` consistent mirrored replies--> COMMANDING_ACTIVE
    COMMANDING_* --quality<``abort_below`` (GOOD)--> ``fallback`` (MONITORING_WAIT, or IDLE)
    COMMANDING_* --end_overlay / safety stop--> MONITORING_READY
    any --close_session--> IDLE (``idle_messages`` datagrams, then silence)

Servo model: first-order lag toward the last accepted command (time constant ``servo_tau``),
rate-limited to the velocity limits. Measured torque = gravity(q) + external + noise.

What KUKA's SDK example clients need from a controller, and this one sends: the IO values of the
``IOAccess`` example (``FRI.In_Bool_Clock_Enabled`` a boolean input, ``FRI.Out_Analog_Deci_Seconds``
an analog output, ``FRI.Out_Integer_Seconds`` a digital output: the SDK looks each one up by name
and type in ``readIORequest`` and aborts with "Could not locate IO ... in monitor message"
otherwise; it writes only outputs), and one requested transformation (``PBase``) for the
transformation-provider examples (``SimulatedTransformationProvider`` provides its data for
the first requested name and fails when there is none). Written outputs are applied and echoed in
the next monitoring message; a write to an unknown IO, an input, or with the wrong type is counted
(``stats.rejected["io"]``) and ignored; commanded transformations are kept in
``transformations`` (``stats.rejected["transformation"]`` for a name never requested). In 2.x it
also sends the measured Cartesian pose (from ``fk``) and redundancy information, the IPO pose in
CARTESIAN_POSE, and in 2.7 ``externalForce``; in 1.15 it echoes accepted commands in
``commandedJointPosition``, which 2.x does not have.
"""

from __future__ import annotations

import logging
import time
from collections import Counter, OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from devices.iiwa.limits import JointLimits
from devices.iiwa.messages import (
    ClientCommandMode,
    CommandMessage,
    ControlMode,
    DriveState,
    FriCodec,
    FriDecodeError,
    FriVersion,
    IoDirection,
    IoType,
    IoValue,
    MonitoringMessage,
    OperationMode,
    OverlayType,
    Quality,
    RedundancyStrategy,
    SafetyState,
    SessionState,
    TransformationValue,
)
from devices.iiwa.quality import QualityConfig, QualityModel

Array = NDArray[np.float64]
Gravity = Callable[[Array], Array]
Kinematics = Callable[[Array], Array]  # q -> T_base_flange (4x4, metres)

EXAMPLE_IO: tuple[IoValue, ...] = (
    IoValue("FRI.In_Bool_Clock_Enabled", IoType.BOOLEAN, IoDirection.INPUT, 1),
    IoValue("FRI.Out_Analog_Deci_Seconds", IoType.ANALOG, IoDirection.OUTPUT, 0.0),
    IoValue("FRI.Out_Integer_Seconds", IoType.DIGITAL, IoDirection.OUTPUT, 0),
)
"""The IO values KUKA's IOAccess example client reads and writes."""
EXAMPLE_TRANSFORMATIONS: tuple[str, ...] = ("PBase",)
"""The transformation the transformation-provider examples provide."""
log = logging.getLogger(__name__)

TRANSITIONS: dict[tuple[SessionState, str], SessionState] = {
    (SessionState.IDLE, "open_session"): SessionState.MONITORING_WAIT,
    (SessionState.MONITORING_WAIT, "quality_good"): SessionState.MONITORING_READY,
    (SessionState.MONITORING_READY, "quality_poor"): SessionState.MONITORING_WAIT,
    (SessionState.MONITORING_READY, "overlay_start"): SessionState.COMMANDING_WAIT,
    (SessionState.COMMANDING_WAIT, "synchronised"): SessionState.COMMANDING_ACTIVE,
    (SessionState.COMMANDING_WAIT, "overlay_end"): SessionState.MONITORING_READY,
    (SessionState.COMMANDING_ACTIVE, "overlay_end"): SessionState.MONITORING_READY,
    (SessionState.COMMANDING_WAIT, "safety_stop"): SessionState.MONITORING_READY,
    (SessionState.COMMANDING_ACTIVE, "safety_stop"): SessionState.MONITORING_READY,
}
"""The only place the simulator decides its session state (plus quality fallback and close)."""


@dataclass
class SimConfig:
    send_period_ms: int = 5
    receive_multiplier: int = 1
    client_command_mode: ClientCommandMode = ClientCommandMode.POSITION
    control_mode: ControlMode = ControlMode.POSITION_CONTROLMODE
    operation_mode: OperationMode = OperationMode.AUTOMATIC_MODE
    version: FriVersion = "1.15"  # 2.7 adds the length + CRC framing
    io: tuple[IoValue, ...] = EXAMPLE_IO
    requested_transformations: tuple[str, ...] = EXAMPLE_TRANSFORMATIONS
    send_period_field: bool = True  # False: omit sendPeriod (a faulty controller, for tests)
    client_command_mode_raw: int | None = None  # a wire value the version lacks (tests)
    safety_state_raw: int | None = None  # likewise
    quality: QualityConfig = field(default_factory=QualityConfig)
    wait_cycles: int = 10  # consistent COMMANDING_WAIT replies before ACTIVE (assumption)
    mirror_tolerance: float = 1e-6  # rad: a COMMANDING_WAIT reply must mirror the IPO position
    abort_below: Quality = Quality.GOOD  # commanding ends when quality falls below this
    fallback: SessionState = SessionState.MONITORING_WAIT  # ... and goes here (or IDLE)
    idle_messages: int = 10  # IDLE datagrams after close_session
    servo_tau: float = 0.01  # s, first-order servo lag
    position_noise: float = 1e-6  # rad (std) on measured joints
    torque_noise: float = 0.05  # Nm (std) on measured torques
    velocity_tolerance: float = 1e-6  # relative slack on the velocity check (rounding)
    history: int = 200  # recent monitoring seqs a reflected counter may name
    limits: JointLimits = field(default_factory=JointLimits.iiwa7)

    def __post_init__(self) -> None:
        if not 1 <= self.send_period_ms <= 100:
            raise ValueError(f"send period {self.send_period_ms} ms outside 1..100")
        if self.receive_multiplier < 1:
            raise ValueError("receive multiplier must be >= 1")


@dataclass
class SimStats:
    sent: int = 0
    commands: int = 0
    accepted: int = 0
    rejected: Counter[str] = field(default_factory=Counter)
    safety_stops: int = 0
    latencies: list[float] = field(default_factory=list)  # s, per valid command
    keep_latencies: bool = True


class ControllerSim:
    def __init__(
        self,
        config: SimConfig | None = None,
        q0: Array | None = None,
        gravity: Gravity | None = None,
        seed: int = 0,
        fk: Kinematics | None = None,
    ) -> None:
        self.config = c = config or SimConfig()
        self.codec = FriCodec(c.version)
        self.gravity = gravity
        self.fk = fk
        self.io: dict[str, IoValue] = {v.name: v for v in c.io}
        self.transformations: dict[str, TransformationValue] = {}
        self.rng = np.random.default_rng(seed)
        self.q = (np.zeros(7) if q0 is None else np.asarray(q0, dtype=np.float64)).reshape(7)
        self.q = self.q.copy()
        self.target = self.q.copy()  # servo target: last accepted command or hold position
        self.ipo = self.q.copy()
        self.commanded_torque = np.zeros(7)
        self.external_torque = np.zeros(7)
        self.external_torque_hook: Callable[[float], Array] | None = None
        self.state = SessionState.IDLE
        self.quality = Quality.POOR
        self.safety_state = SafetyState.NORMAL_OPERATION
        self.safety_reason = ""
        self.session_open = False
        self.overlay_requested = False
        self.stats = SimStats()
        self._qm = QualityModel(c.quality, c.receive_multiplier)
        self._seq = 0
        self._last_cmd_seq = 0
        self._sent: OrderedDict[int, float] = OrderedDict()  # seq -> send time
        self._sent_state: dict[int, SessionState] = {}  # seq -> the state that message carried
        self._wait_ok = 0
        self._idle_left = 0
        self._last_tick: float | None = None
        self._prev_accepted: Array | None = None
        self._prev_seq = 0  # monitoring seq the previous accepted command answered
        self.events: list[str] = []  # application-side log lines ("switched from X to Y")
        self.command_log: list[tuple[float, Array]] | None = None  # set to [] to record
        """(time, jointPosition) of every command accepted in COMMANDING_ACTIVE, if a list."""
        self.reflected_log: list[int] | None = None  # set to [] to record reflected counters
        self.command_cycles: list[int] | None = None  # set to [] with command_log
        """Beside each ``command_log`` entry: the monitoring cycles since the previous accepted
        command (1, or more when replies were lost: the robot's own spacing of the two)."""

    def __repr__(self) -> str:
        return (
            f"<ControllerSim {self.state.name} {self.quality.name} "
            f"{self.safety_state.name} sent={self.stats.sent} cmds={self.stats.commands}>"
        )

    @property
    def send_period(self) -> float:
        return self.config.send_period_ms * 1e-3

    @property
    def command_period(self) -> float:
        return self.send_period * self.config.receive_multiplier

    # -- the robot application ---------------------------------------------------------------
    def open_session(self, now: float) -> None:
        """``new FRISession(...)``: start sending MONITORING_WAIT with quality POOR."""
        self.session_open = True
        self._qm.reset()
        self.quality = Quality.POOR
        self._idle_left = 0
        self._set_state(SessionState.MONITORING_WAIT, "session opened")

    def start_overlay(self, now: float) -> None:
        """``lbr.move(positionHold(...).addMotionOverlay(jointOverlay))``: taken up when READY."""
        if not self.session_open:
            raise RuntimeError("no FRI session open")
        self.overlay_requested = True

    def end_overlay(self, now: float) -> None:
        self.overlay_requested = False
        self._event("overlay_end", "overlay motion ended")

    def close_session(self, now: float) -> None:
        """``FRISession.close()``: a few IDLE datagrams, then silence."""
        self.session_open = False
        self.overlay_requested = False
        self._idle_left = self.config.idle_messages
        self._set_state(SessionState.IDLE, "session closed")

    def acknowledge(self) -> None:
        """Acknowledge a safety stop (the operator on the smartPAD)."""
        self.safety_state = SafetyState.NORMAL_OPERATION
        self.safety_reason = ""

    def set_external_torque(self, tau: Array) -> None:
        self.external_torque = np.asarray(tau, dtype=np.float64).reshape(7).copy()

    def note_sent(self, now: float) -> None:
        """The I/O shell sent the last datagram at ``now`` (latency is measured from here)."""
        last = (self._seq - 1) & 0xFFFFFFFF
        if last in self._sent:
            self._sent[last] = now

    @property
    def sending(self) -> bool:
        return self.session_open or self._idle_left > 0

    # -- per cycle ---------------------------------------------------------------------------
    def tick(self, now: float, wall: float | None = None) -> bytes | None:
        """One send period: move the servo, update quality and state, return the datagram."""
        dt = self.send_period if self._last_tick is None else max(0.0, now - self._last_tick)
        self._last_tick = now
        self._servo(dt)
        if not self.sending:
            return None
        if self.state is SessionState.IDLE:
            self._idle_left -= 1
        else:
            self._update_quality()
        msg = self._monitoring(now, time.time() if wall is None else wall)
        if msg.session_state is not SessionState.IDLE:
            self._qm.sent(msg.sequence_counter)
        self._sent[msg.sequence_counter] = now
        self._sent_state[msg.sequence_counter] = msg.session_state
        while len(self._sent) > self.config.history:
            self._sent_state.pop(self._sent.popitem(last=False)[0], None)
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        self.stats.sent += 1
        return self.codec.encode_monitoring(msg)

    def _servo(self, dt: float) -> None:
        if dt <= 0:
            return
        lim = self.config.limits
        step = (self.target - self.q) * (1.0 - np.exp(-dt / self.config.servo_tau))
        step = np.clip(step, -lim.qd_max * dt, lim.qd_max * dt)
        self.q = np.clip(self.q + step, lim.q_min, lim.q_max)

    def _update_quality(self) -> None:
        q = self._qm.quality(self.send_period)
        if q is not self.quality:
            self.events.append(f"quality {self.quality.name} -> {q.name}")
            self.quality = q
        good = q >= Quality.GOOD
        st = self.state
        if st is SessionState.MONITORING_WAIT and good:
            self._event("quality_good", f"quality {q.name}")
        elif st is SessionState.MONITORING_READY and not good:
            self._event("quality_poor", f"quality {q.name}")
        elif (
            st in (SessionState.COMMANDING_WAIT, SessionState.COMMANDING_ACTIVE)
            and q < self.config.abort_below
        ):
            self.overlay_requested = False
            self.target = self.q.copy()
            if self.config.fallback is SessionState.IDLE:
                self.close_session(0.0)
            else:
                self._set_state(self.config.fallback, f"overlay aborted: quality {q.name}")
        if (
            st is SessionState.MONITORING_READY  # at least one READY message went out
            and self.state is SessionState.MONITORING_READY
            and self.overlay_requested
            and self.safety_state is SafetyState.NORMAL_OPERATION
        ):
            self.ipo = self.q.copy()
            self.target = self.q.copy()
            self._prev_accepted = None
            self._wait_ok = 0
            self._event("overlay_start", "overlay motion started")

    def _monitoring(self, now: float, wall: float) -> MonitoringMessage:
        c = self.config
        lim = c.limits
        noise_q = self.rng.normal(0.0, c.position_noise, 7) if c.position_noise else 0.0
        measured = np.clip(self.q + noise_q, lim.q_min - 1e-3, lim.q_max + 1e-3)
        ext = self.external_torque.copy()
        if self.external_torque_hook is not None:
            ext = ext + np.asarray(self.external_torque_hook(now), dtype=np.float64).reshape(7)
        tau = self.gravity(self.q) if self.gravity is not None else np.zeros(7)
        tau = np.asarray(tau, dtype=np.float64) + ext
        if c.torque_noise:
            tau = tau + self.rng.normal(0.0, c.torque_noise, 7)
            ext = ext + self.rng.normal(0.0, c.torque_noise, 7)
        commanding = self.state in (SessionState.COMMANDING_WAIT, SessionState.COMMANDING_ACTIVE)
        drives = (
            DriveState.OFF
            if self.safety_state is not SafetyState.NORMAL_OPERATION
            else DriveState.ACTIVE
        )
        sec = int(wall)
        v1 = c.version == "1.15"
        pose = redundancy = ipo_pose = ipo_red = force = None
        if not v1:
            pose = self._pose(self.q)
            redundancy = (RedundancyStrategy.E1, float(self.q[2]))
            if commanding and c.client_command_mode is ClientCommandMode.CARTESIAN_POSE:
                ipo_pose, ipo_red = (
                    self._pose(self.ipo),
                    (RedundancyStrategy.E1, float(self.ipo[2])),
                )
            if c.version == "2.7":
                force = np.zeros(6)
        return MonitoringMessage(
            sequence_counter=self._seq,
            reflected_sequence_counter=self._last_cmd_seq,
            session_state=self.state,
            quality=self.quality,
            send_period_ms=c.send_period_ms if c.send_period_field else None,
            receive_multiplier=c.receive_multiplier,
            number_of_joints=7,
            safety_state=self.safety_state if c.safety_state_raw is None else None,
            safety_state_raw=c.safety_state_raw,
            drive_states=(drives,) * 7,
            operation_mode=c.operation_mode,
            control_mode=c.control_mode,
            measured_q=measured,
            measured_torque=tau,
            commanded_q=self.target.copy() if v1 else None,
            commanded_torque=self.commanded_torque.copy(),
            external_torque=ext,
            timestamp=(sec, min(int((wall - sec) * 1e9), 999_999_999)),
            ipo_q=self.ipo.copy() if commanding else None,
            client_command_mode=c.client_command_mode
            if c.client_command_mode_raw is None
            else None,
            client_command_mode_raw=c.client_command_mode_raw,
            overlay_type=OverlayType.JOINT if commanding else OverlayType.NO_OVERLAY,
            tracking_performance=1.0 if self.state is SessionState.COMMANDING_ACTIVE else 0.0,
            io=tuple(self.io.values()),
            requested_transformations=tuple(
                TransformationValue(name) for name in c.requested_transformations
            ),
            measured_cartesian_pose=pose,
            measured_redundancy=redundancy,
            ipo_cartesian_pose=ipo_pose,
            ipo_redundancy=ipo_red,
            external_force=force,
        )

    def _pose(self, q: Array) -> Array:
        """2.x wire form of the flange pose: [tx, ty, tz] in mm, then [qw, qx, qy, qz]."""
        from scipy.spatial.transform import Rotation

        T = np.eye(4) if self.fk is None else np.asarray(self.fk(q), dtype=np.float64)
        x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
        return np.array([*(T[:3, 3] * 1e3), w, x, y, z])

    def _apply_side_channels(self, cmd: CommandMessage) -> None:
        """IO writes and commanded transformations (any state but IDLE)."""
        for io in cmd.write_io:
            cur = self.io.get(io.name)
            if cur is None or cur.direction is not IoDirection.OUTPUT or cur.type is not io.type:
                self._reject("io", f"write to {io.name!r} ({io.type.name}) refused")
                continue
            self.io[io.name] = IoValue(io.name, cur.type, cur.direction, io.value)
        for t in cmd.transformations:
            if t.name not in self.config.requested_transformations:
                self._reject("transformation", f"transformation {t.name!r} was not requested")
                continue
            self.transformations[t.name] = t

    # -- commands ----------------------------------------------------------------------------
    def _reject(self, reason: str, detail: str) -> None:
        self.stats.rejected[reason] += 1
        log.debug("command rejected (%s): %s", reason, detail)

    def receive_datagram(self, data: bytes, now: float) -> CommandMessage | None:
        """Validate one command; returns it if accepted."""
        self.stats.commands += 1
        try:
            cmd = self.codec.decode_command(data)
        except FriDecodeError as e:
            self._reject(e.reason, e.detail)
            return None
        sent_at = self._sent.get(cmd.reflected_sequence_counter)
        if sent_at is None:
            self._reject("unknown_reflected", f"reflects seq {cmd.reflected_sequence_counter}")
            return None
        self._last_cmd_seq = cmd.sequence_counter
        if self.reflected_log is not None:
            self.reflected_log.append(cmd.reflected_sequence_counter)
        latency = now - sent_at
        if self.stats.keep_latencies:
            self.stats.latencies.append(latency)
        self._qm.reply(cmd.reflected_sequence_counter, latency, self.send_period)
        self._apply_side_channels(cmd)
        st = self.state
        commanding = (SessionState.COMMANDING_WAIT, SessionState.COMMANDING_ACTIVE)
        # a reply is judged by the state of the message it answers: the answer to the last
        # MONITORING_READY message may arrive after the switch to COMMANDING_WAIT
        answered = self._sent_state.get(cmd.reflected_sequence_counter, st)
        if st not in commanding or answered not in commanding:
            self.stats.accepted += 1
            return cmd
        mode = self.config.client_command_mode
        missing = []
        if mode is ClientCommandMode.CARTESIAN_POSE:
            # no IK here: the simulated robot holds; a reply must carry the pose it mirrors
            if cmd.cartesian_pose is None:
                self._reject("missing_field", f"{st.name}/CARTESIAN_POSE needs cartesianPose")
                return None
            if st is SessionState.COMMANDING_WAIT:
                self._wait_ok += 1
                if self._wait_ok >= self.config.wait_cycles:
                    self._event("synchronised", "client synchronised")
            self.stats.accepted += 1
            return cmd
        if cmd.joint_position is None:
            missing.append("jointPosition")
        if mode is ClientCommandMode.TORQUE and cmd.joint_torque is None:
            missing.append("jointTorque")
        if mode is ClientCommandMode.WRENCH and cmd.wrench is None:
            missing.append("cartesianWrenchFeedForward")
        if missing:
            self._reject("missing_field", f"{st.name}/{mode.name} needs {', '.join(missing)}")
            return None
        assert cmd.joint_position is not None
        if st is SessionState.COMMANDING_WAIT:
            if np.max(np.abs(cmd.joint_position - self.ipo)) <= self.config.mirror_tolerance:
                self._wait_ok += 1
                if self._wait_ok >= self.config.wait_cycles:
                    self._prev_accepted = self.ipo.copy()
                    self._prev_seq = cmd.reflected_sequence_counter
                    self._event("synchronised", "client synchronised")
            else:
                self._wait_ok = 0
                self._reject("not_mirroring", "COMMANDING_WAIT reply differs from the IPO position")
                return None
            self.stats.accepted += 1
            return cmd
        violation = self._limit_violation(cmd.joint_position, cmd.reflected_sequence_counter)
        if violation:
            self._safety_stop(violation)
            self._reject("limit_violation", violation)
            return None
        if self.command_cycles is not None:
            self.command_cycles.append(
                max(1, (cmd.reflected_sequence_counter - self._prev_seq) & 0xFFFFFFFF)
            )
        self.target = cmd.joint_position.copy()
        self._prev_accepted = self.target.copy()
        self._prev_seq = cmd.reflected_sequence_counter
        if self.command_log is not None:
            self.command_log.append((now, self.target.copy()))
        if cmd.joint_torque is not None:
            self.commanded_torque = cmd.joint_torque.copy()
        self.stats.accepted += 1
        return cmd

    def _limit_violation(self, q: Array, reflected: int) -> str:
        lim = self.config.limits
        bad = np.nonzero((q < lim.q_min) | (q > lim.q_max))[0]
        if bad.size:
            j = int(bad[0])
            return (
                f"A{j + 1} position {np.degrees(q[j]):.2f} deg outside "
                f"[{np.degrees(lim.q_min[j]):.1f}, {np.degrees(lim.q_max[j]):.1f}] deg"
            )
        if self._prev_accepted is not None:
            # elapsed time from the monitoring messages answered (lost commands widen it)
            cycles = max(1, (reflected - self._prev_seq) & 0xFFFFFFFF)
            v = np.abs(q - self._prev_accepted) / (cycles * self.send_period)
            vmax = lim.qd_max * (1 + self.config.velocity_tolerance) + 1e-12
            bad = np.nonzero(v > vmax)[0]
            if bad.size:
                j = int(bad[0])
                return (
                    f"A{j + 1} velocity {np.degrees(v[j]):.1f} deg/s over the limit "
                    f"{np.degrees(lim.qd_max[j]):.1f} deg/s"
                )
        return ""

    def _safety_stop(self, reason: str) -> None:
        self.safety_state = SafetyState.SAFETY_STOP_LEVEL_0
        self.safety_reason = reason
        self.stats.safety_stops += 1
        self.target = self.q.copy()  # stop where it stands
        self.overlay_requested = False
        self.events.append(f"safety stop: {reason}")
        log.warning("simulated safety stop: %s", reason)
        self._event("safety_stop", reason)

    # -- state ---------------------------------------------------------------------------------
    def _event(self, name: str, why: str) -> None:
        new = TRANSITIONS.get((self.state, name))
        if new is not None:
            self._set_state(new, why)

    def _set_state(self, new: SessionState, why: str) -> None:
        if new is self.state:
            return
        line = f"FRI session switched from '{self.state.name}' to '{new.name}' ({why})"
        self.events.append(line)
        log.info(line)
        self.state = new
