"""The robot-controller simulator, sans-I/O: state machine, fields, command validation."""

from __future__ import annotations

import numpy as np
import pytest

from devices.iiwa.messages import (
    ClientCommandMode,
    CommandMessage,
    DriveState,
    Quality,
    SafetyState,
    SessionState,
    decode_monitoring,
    encode_command,
)
from devices.iiwa.model import IiwaModel
from devices.iiwa.quality import QualityConfig, QualityModel
from devices.iiwa.session import FriSession
from devices.iiwa.simulator import TRANSITIONS, ControllerSim, SimConfig

S = SessionState
Q0 = np.array([0.0, 0.5, 0.0, -1.0, 0.0, 0.5, 0.0])
T = 0.005


class Loop:
    """Simulator and client session wired back to back on a fake clock (no sockets)."""

    def __init__(self, sim: ControllerSim, session: FriSession | None = None) -> None:
        self.sim, self.session = sim, session or FriSession()
        self.now = 0.0
        self.answer = True

    def run(self, cycles: int) -> None:
        for _ in range(cycles):
            data = self.sim.tick(self.now, wall=1_700_000_000.0 + self.now)
            if data is not None:
                self.session.receive_datagram(data, self.now + 1e-4)
                for reply in self.session.datagrams_to_send():
                    if self.answer:
                        self.sim.receive_datagram(reply, self.now + 2e-4)
            self.now += T


def test_monitoring_message_carries_every_field() -> None:
    sim = ControllerSim(SimConfig(), q0=Q0, gravity=IiwaModel().gravity)
    sim.open_session(0.0)
    m = decode_monitoring(sim.tick(0.0, wall=1_700_000_000.25) or b"")
    assert m.session_state is S.MONITORING_WAIT and m.quality is Quality.POOR
    assert m.send_period_ms == 5 and m.receive_multiplier == 1
    assert m.number_of_joints == 7 and m.drive_states == (DriveState.ACTIVE,) * 7
    assert m.safety_state is SafetyState.NORMAL_OPERATION
    assert m.operation_mode is not None and m.control_mode is not None
    for arr in (
        m.measured_q,
        m.measured_torque,
        m.commanded_q,
        m.commanded_torque,
        m.external_torque,
    ):
        assert arr is not None and arr.shape == (7,)
    assert m.timestamp == (1_700_000_000, 250_000_000)
    assert m.client_command_mode is ClientCommandMode.POSITION
    assert m.ipo_q is None  # only in the commanding states
    # measured torque = gravity (Pinocchio RNEA) + noise
    assert m.measured_torque is not None
    np.testing.assert_allclose(m.measured_torque, IiwaModel().gravity(Q0), atol=0.3)
    assert np.max(np.abs(m.measured_torque)) > 5.0  # the arm is not weightless


def test_full_session_walk_to_active_and_back_to_idle() -> None:
    sim = ControllerSim(SimConfig(), q0=Q0)
    loop = Loop(sim)
    loop.run(5)
    assert sim.stats.sent == 0  # no session: the controller is silent
    sim.open_session(loop.now)
    sim.start_overlay(loop.now)  # taken up once READY
    seen = []
    for _ in range(200):
        loop.run(1)
        if not seen or seen[-1] is not loop.session.state:
            seen.append(loop.session.state)
    assert seen == [S.MONITORING_WAIT, S.MONITORING_READY, S.COMMANDING_WAIT, S.COMMANDING_ACTIVE]
    m = loop.session.last
    assert m is not None and m.ipo_q is not None and m.tracking_performance == 1.0
    sim.close_session(loop.now)
    loop.run(30)
    assert loop.session.state is S.IDLE
    assert sim.stats.sent == loop.session.stats.received  # then silence
    assert not sim.stats.rejected


def test_no_replies_keep_quality_poor_and_state_waiting() -> None:
    sim = ControllerSim(SimConfig(), q0=Q0)
    loop = Loop(sim)
    loop.answer = False
    sim.open_session(0.0)
    loop.run(300)
    assert sim.state is S.MONITORING_WAIT and sim.quality is Quality.POOR


def test_quality_drop_while_commanding_falls_back() -> None:
    sim = ControllerSim(SimConfig(), q0=Q0)
    loop = Loop(sim)
    sim.open_session(0.0)
    sim.start_overlay(0.0)
    loop.run(150)
    assert sim.state is S.COMMANDING_ACTIVE
    loop.answer = False
    loop.run(20)
    assert sim.quality < Quality.GOOD
    assert sim.state is S.MONITORING_WAIT
    assert any("overlay aborted" in e for e in sim.events)


def active_sim() -> tuple[ControllerSim, Loop]:
    sim = ControllerSim(SimConfig(), q0=Q0)
    loop = Loop(sim)
    sim.open_session(0.0)
    sim.start_overlay(0.0)
    loop.run(150)
    assert sim.state is S.COMMANDING_ACTIVE
    return sim, loop


def last_seq(sim: ControllerSim) -> int:
    return (sim._seq - 1) & 0xFFFFFFFF


def test_position_limit_violation_triggers_a_safety_stop() -> None:
    sim, loop = active_sim()
    bad = Q0.copy()
    bad[1] = np.radians(121.0)  # A2 limit is 120 deg
    sim.tick(loop.now)
    assert (
        sim.receive_datagram(encode_command(CommandMessage(9999, last_seq(sim), bad)), loop.now)
        is None
    )
    assert sim.safety_state is SafetyState.SAFETY_STOP_LEVEL_0
    assert sim.stats.rejected["limit_violation"] == 1 and "A2 position" in sim.safety_reason
    m = decode_monitoring(sim.tick(loop.now + T) or b"")
    assert m.safety_state is SafetyState.SAFETY_STOP_LEVEL_0
    assert m.drive_states == (DriveState.OFF,) * 7
    assert m.session_state is S.MONITORING_READY  # overlay aborted
    np.testing.assert_allclose(sim.target, sim.q)  # the robot stops where it stands


def test_velocity_violation_triggers_a_safety_stop() -> None:
    sim, loop = active_sim()
    jump = Q0 + np.array([0, 0, 0, 0, 0, 0, 0.02])  # 0.02 rad in 5 ms = 4 rad/s > 3.14
    sim.tick(loop.now)
    sim.receive_datagram(encode_command(CommandMessage(9999, last_seq(sim), jump)), loop.now)
    assert sim.safety_state is SafetyState.SAFETY_STOP_LEVEL_0
    assert "A7 velocity" in sim.safety_reason
    sim.acknowledge()
    assert sim.safety_state is SafetyState.NORMAL_OPERATION


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"\x01\x02garbage", "parse"),
        (bytes.fromhex("0a080881800d10031807"), "unknown_reflected"),  # reflects seq 7: unseen
    ],
)
def test_bad_commands_are_rejected_and_counted(payload: bytes, reason: str) -> None:
    sim = ControllerSim(SimConfig(history=5), q0=Q0)
    sim.open_session(0.0)
    for i in range(20):
        sim.tick(i * T)
    assert sim.receive_datagram(payload, 0.1) is None
    assert sim.stats.rejected[reason] == 1
    assert sim.safety_state is SafetyState.NORMAL_OPERATION


def test_commanding_requires_the_mode_fields() -> None:
    sim = ControllerSim(SimConfig(client_command_mode=ClientCommandMode.TORQUE), q0=Q0)
    loop = Loop(sim)
    sim.open_session(0.0)
    sim.start_overlay(0.0)
    loop.run(150)
    assert sim.state is S.COMMANDING_ACTIVE  # the session sends jointTorque in TORQUE mode
    sim.tick(loop.now)
    sim.receive_datagram(encode_command(CommandMessage(9999, last_seq(sim), Q0)), loop.now)
    assert sim.stats.rejected["missing_field"] == 1


def test_servo_follows_commands_with_lag() -> None:
    sim, loop = active_sim()
    target = Q0 + 0.001
    sim.tick(loop.now)
    sim.receive_datagram(encode_command(CommandMessage(9999, last_seq(sim), target)), loop.now)
    for i in range(1, 5):  # 4 periods: first-order lag, error e^(-4 T / tau) of the step
        sim.tick(loop.now + i * T)
    expected = target - 0.001 * np.exp(-4 * T / sim.config.servo_tau)
    np.testing.assert_allclose(sim.q, expected, atol=2e-5)  # 1e-6 rad position noise
    assert np.all(np.abs(sim.q - target) > 1e-5)  # lag, not a jump


def test_transition_table_reaches_every_state() -> None:
    reached = {S.IDLE} | set(TRANSITIONS.values())
    assert reached == set(S)


def test_quality_model_thresholds() -> None:
    qm = QualityModel(QualityConfig(window=100))
    seq = 0

    def cycle(answer: bool, latency: float = 0.0002) -> None:
        nonlocal seq
        qm.sent(seq)
        if answer:
            qm.reply(seq, latency, T)
        seq += 1

    assert qm.quality(T) is Quality.POOR
    for i in range(101):
        cycle(answer=i % 10 != 0, latency=0.0002 + 1e-6 * (i % 3))  # 90 % on time
    assert qm.quality(T) is Quality.FAIR
    for _ in range(101):
        cycle(True)
    assert qm.quality(T) is Quality.EXCELLENT
    for _ in range(3):
        cycle(True, latency=0.006)  # later than the next send: not on time
    cycle(True)
    assert qm.quality(T) is Quality.GOOD


def test_quality_model_counts_one_reply_per_multiplier_period_and_late_judgement() -> None:
    qm = QualityModel(QualityConfig(window=50, on_time_fraction=2.0), multiplier=3)
    for seq in range(400):
        qm.sent(seq)
        if seq % 3 == 2 and seq >= 1:
            qm.reply(seq - 1, 0.009, T)  # answers the previous message, 1.8 periods late
    assert qm.on_time_ratio == 1.0
    assert qm.quality(T) >= Quality.GOOD


def test_external_torque_hooks_show_in_measured_and_external_torque() -> None:
    cfg = SimConfig(torque_noise=0.0)
    sim = ControllerSim(cfg, q0=Q0, gravity=IiwaModel().gravity)
    sim.open_session(0.0)
    sim.set_external_torque(np.array([0, 0, 0, 5.0, 0, 0, 0]))
    sim.external_torque_hook = lambda now: np.array([0, 1.0, 0, 0, 0, 0, 0]) * now
    m = decode_monitoring(sim.tick(2.0) or b"")
    assert m.external_torque is not None and m.measured_torque is not None
    np.testing.assert_allclose(m.external_torque, [0, 2.0, 0, 5.0, 0, 0, 0])
    np.testing.assert_allclose(
        m.measured_torque, IiwaModel().gravity(Q0) + m.external_torque, atol=1e-9
    )
