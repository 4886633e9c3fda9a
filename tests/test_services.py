"""The pipeline host: services, request routing by registration, and the typed event bus."""

from __future__ import annotations

import asyncio
import logging
from pathlib import Path
from typing import Any, ClassVar

import pytest

from clients.unity_stub.client import StubClient
from clients.unity_stub.scenarios import scenario
from protocol.messages import Alert, GetFrame, HmdPose, Ping
from server.app import Daemon
from server.config import ConfigError, load_config
from server.events import (
    ClickerEventBase,
    ClickerNudge,
    ClickerSelect,
    DeviceEvent,
    EventBus,
    MarkerLost,
)
from server.routing import Request, Router, Rule, message_type
from server.services.base import Service, ServiceContext, ServiceStatus
from tests.conftest import DEVICES_OFF

# -- the router ----------------------------------------------------------------------------------


def test_router_derives_the_state_changing_set_from_registrations() -> None:
    r = Router()
    r.register(GetFrame, lambda req: None, Rule.any)
    r.register(HmdPose, lambda req: None, Rule.lease_holder, owner="hmd")
    assert r.state_changing == frozenset({"hmd_pose"})
    assert r.route("hmd_pose") is not None and r.route("hmd_pose").owner == "hmd"  # type: ignore[union-attr]
    with pytest.raises(ValueError, match="already served by 'hmd'"):
        r.register(HmdPose, lambda req: None, Rule.any)
    r.unregister_owner("hmd")
    assert r.route("hmd_pose") is None and r.state_changing == frozenset()


def test_message_type_needs_a_type_literal() -> None:
    assert message_type(Ping) == "ping"
    with pytest.raises(TypeError):
        message_type(Request)  # type: ignore[arg-type]


async def test_the_daemon_derives_rules_for_the_core_and_its_services(tmp_path: Path) -> None:
    cfg = {"server.port": 0, "data_dir": str(tmp_path / "data"), **DEVICES_OFF}
    d = Daemon(load_config(None, cfg))
    await d.start()
    try:
        assert {"take_lease", "release_lease", "hmd_pose"} <= d.router.state_changing
        assert "get_frame" not in d.router.state_changing
        assert d.router.route("hmd_pose").owner == "hmd"  # type: ignore[union-attr]
    finally:
        await d.stop()


# -- the event bus ------------------------------------------------------------------------------


def test_bus_delivers_by_type_and_base_type() -> None:
    bus = EventBus()
    selects: list[ClickerSelect] = []
    clicker: list[ClickerEventBase] = []
    everything: list[DeviceEvent] = []
    bus.subscribe(ClickerSelect, selects.append)
    bus.subscribe(ClickerEventBase, clicker.append)
    undo = bus.subscribe(DeviceEvent, everything.append)
    s = ClickerSelect(stamp=1.0, device_id=3)
    n = ClickerNudge(stamp=2.0, device_id=3, velocity_m_s=(0.001, 0.0))
    m = MarkerLost(stamp=3.0, tool="head", role="patient", frame="O_head", reason="missing")
    assert bus.emit(s) == 3 and bus.emit(n) == 2 and bus.emit(m) == 1
    assert selects == [s] and clicker == [s, n] and everything == [s, n, m]
    undo()
    assert bus.emit(m) == 0
    assert m.source == "ndi" and s.source == "clicker"


def test_a_failing_handler_is_logged_and_the_others_still_run(
    caplog: pytest.LogCaptureFixture,
) -> None:
    bus = EventBus()
    got: list[DeviceEvent] = []

    def bad(ev: DeviceEvent) -> None:
        raise RuntimeError("boom")

    bus.subscribe(DeviceEvent, bad)
    bus.subscribe(DeviceEvent, got.append)
    with caplog.at_level(logging.ERROR, logger="ramsd.events"):
        bus.emit(ClickerSelect(stamp=0.0, device_id=1))
    assert len(got) == 1 and bus.handler_errors == 1
    assert "event handler failed" in caplog.text


# -- services over TCP --------------------------------------------------------------------------


class Recorder(Service):
    """A service that serves ``hmd_pose`` in three ways and records its life cycle."""

    name = "recorder"
    order: ClassVar[list[str]] = []

    def __init__(self, mode: str = "raise", fail_start: bool = False) -> None:
        self.mode = mode
        self.fail_start = fail_start
        self.ctx: ServiceContext | None = None
        self.devices_at_start: list[str] = []

    async def start(self, ctx: ServiceContext) -> None:
        self.ctx = ctx
        Recorder.order.append("start")
        if self.fail_start:
            try:
                raise OSError(98, "address in use")
            except OSError as e:
                raise RuntimeError("could not bind 0.0.0.0:30200") from e
        ctx.register(HmdPose, self.handle, Rule.lease_holder)

    def handle(self, req: Request[HmdPose]) -> Any:
        if self.mode == "raise":
            raise KeyError("a bug in a pipeline")
        if self.mode == "slow":
            return self._slow(req)
        return Alert(level="info", code="ok", message=f"hello {req.session.client}")

    async def _slow(self, req: Request[HmdPose]) -> Alert:
        await asyncio.sleep(0.3)
        return Alert(level="info", code="done", message="slow work finished")

    async def stop(self) -> None:
        Recorder.order.append("stop")

    def status(self) -> ServiceStatus:
        return ServiceStatus("serving", True, detail="recording", counters={"x": 1})


async def _daemon(tmp_path: Path, *services: Service, **overrides: Any) -> Daemon:
    cfg = {"server.port": 0, "data_dir": str(tmp_path / "data"), **DEVICES_OFF, **overrides}
    d = Daemon(load_config(None, cfg), services=list(services))
    await d.start()
    return d


async def test_a_raising_handler_gives_internal_with_a_ref_in_the_log(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    d = await _daemon(tmp_path, Recorder("raise"))
    try:
        async with StubClient(port=d.port, name="op", role="operator") as op:
            with caplog.at_level(logging.ERROR, logger="ramsd.session"):
                await op.send(next(scenario("standing")))
                assert (await op.ping())["type"] == "pong"  # the daemon keeps serving
            err = op.errors[-1]
            assert err["code"] == "internal" and err["ref"] in err["message"]
            assert err["ref"] in caplog.text and "KeyError" in caplog.text
    finally:
        await d.stop()


async def test_a_slow_handler_does_not_hold_up_other_requests(tmp_path: Path) -> None:
    d = await _daemon(tmp_path, Recorder("slow"))
    try:
        async with StubClient(port=d.port, name="op", role="operator") as op:
            await op.send({**next(scenario("standing")), "id": 7})
            # while the handler sleeps, pings are answered
            for _ in range(3):
                assert (await op.ping(timeout=0.25))["type"] == "pong"
            for _ in range(50):
                if any(m.get("code") == "done" for m in op.alerts):
                    break
                await asyncio.sleep(0.02)
            done = [m for m in op.alerts if m.get("code") == "done"]
            assert done and done[0]["type"] == "alert"
    finally:
        await d.stop()


async def test_rules_come_from_the_registration(tmp_path: Path) -> None:
    d = await _daemon(tmp_path, Recorder("reply"))
    try:
        async with (
            StubClient(port=d.port, name="op", role="operator") as op,
            StubClient(port=d.port, name="op2", role="operator") as op2,
            StubClient(port=d.port, name="v", role="viewer") as v,
        ):
            msg = next(scenario("standing"))
            await v.send(msg)
            await v.ping()
            assert [e["code"] for e in v.errors] == ["forbidden"]
            await op2.send(msg)
            await op2.ping()
            assert [e["code"] for e in op2.errors] == ["lease_held"]
            await op.send(msg)
            await op.ping()
            assert any(m.get("code") == "ok" and "op" in m["message"] for m in op.alerts)
    finally:
        await d.stop()


async def test_services_start_after_devices_stop_before_and_appear_in_status(
    tmp_path: Path,
) -> None:
    Recorder.order = []
    d = await _daemon(tmp_path, Recorder("reply"), **{"devices.clicker.mode": "simulated"})
    assert "clicker" in d.devices  # devices were up when the service started
    try:
        async with StubClient(port=d.port) as c:
            sub = await c.subscribe("status")
            st = await sub.next()
        names = [s["name"] for s in st["services"]]
        assert names == ["recorder", "workers", "store", "recording"]
        assert st["services"][0]["state"] == "serving" and st["services"][0]["ok"] is True
        assert st["unix_time"] > 1e9 and st["server_time"] > 0
    finally:
        await d.stop()
    assert Recorder.order == ["start", "stop"]
    assert d.router.route("hmd_pose") is None


async def test_a_service_that_fails_to_start_reports_its_root_cause(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.INFO, logger="ramsd"):
        d = await _daemon(tmp_path, Recorder("reply", fail_start=True))
    try:
        health, _workers, _store, _recording = d.service_health()
        assert health.state == "unavailable" and not health.ok
        assert "could not bind 0.0.0.0:30200" in health.detail
        assert "address in use" in health.detail
        assert d.router.route("hmd_pose") is None  # nothing half-registered
        errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
        assert len(errors) == 1 and errors[0].exc_info is None  # one line, no traceback
    finally:
        await d.stop()


def test_service_sections_are_validated_like_device_sections() -> None:
    cfg = load_config(None, {"services.hmd.stale_after_s": 0.25})
    assert cfg.services.hmd.stale_after_s == 0.25  # type: ignore[attr-defined]
    with pytest.raises(ConfigError, match=r"services\.hmd\.colour"):
        load_config(None, {"services.hmd.colour": "red"})
    with pytest.raises(ConfigError, match=r"services\.nosuch"):
        load_config(None, {"services.nosuch.enabled": True})
    with pytest.raises(ConfigError, match=r"services\.hmd\.stale_after_s"):
        load_config(None, {"services.hmd.stale_after_s": "0.5"})
    off = Daemon(load_config(None, {**DEVICES_OFF, "services.hmd.enabled": False}))
    names = [s.name for s in off._service_list]
    # the avatar service starts without the hmd one and reports itself unavailable
    assert names == ["avatar", "execution", "navigation", "calibration", "planning", "workflow"]
