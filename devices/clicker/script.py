"""Scripted clicker gestures for the simulator: a pure function of time since the start.

A script is a comma-separated list of ``kind:duration_s[:amplitude]`` steps, e.g.
``"idle:0.5,press:0.15,idle:0.5,hold:1.5,sweep_x:2:0.8,loop"``:

- ``idle:D``: nothing pressed, stick centred, for D s (the clicker still sends at 50 Hz);
- ``press:D``: the button down for D s, then 0.1 s released (a click when D < long_press_s);
- ``hold:D``: the same, meant to be long (D >= long_press_s gives confirm/cancel);
- ``sweep_x:D[:A]`` / ``sweep_y:D[:A]``: the stick swept along x (y) as one sine period of
  amplitude A (fraction of full scale, default 1.0): 0 -> +A -> 0 -> -A -> 0 over D s;
- ``circle:D[:A]``: the stick moved once around a circle of radius A;
- ``stick:D:AX:AY``: the stick held at (AX, AY) for D s;
- a final ``loop`` repeats the whole script.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from protocol import clicker as wire

StepKind = Literal["idle", "press", "hold", "sweep_x", "sweep_y", "circle", "stick"]
_KINDS: tuple[str, ...] = ("idle", "press", "hold", "sweep_x", "sweep_y", "circle", "stick")
RELEASE_GAP_S = 0.1
_ARITY: dict[str, tuple[int, int]] = {
    "idle": (1, 1),
    "press": (1, 1),
    "hold": (1, 1),
    "sweep_x": (1, 2),
    "sweep_y": (1, 2),
    "circle": (1, 2),
    "stick": (3, 3),
}


class ScriptError(ValueError):
    """A script string that does not parse (the user's mistake)."""


@dataclass(frozen=True)
class Step:
    kind: StepKind
    duration_s: float
    amplitude: float = 1.0
    amplitude_y: float = 0.0

    @property
    def length_s(self) -> float:
        """Time the step occupies (press and hold add the release gap)."""
        extra = RELEASE_GAP_S if self.kind in ("press", "hold") else 0.0
        return self.duration_s + extra


@dataclass(frozen=True)
class StickState:
    """What the simulated clicker's hardware shows at an instant (wire units)."""

    buttons: int = 0
    joy_x: int = 0
    joy_y: int = 0


def _to_wire(f: float) -> int:
    f = max(-1.0, min(1.0, f))
    return round(f * wire.JOYSTICK_FULL_SCALE)


@dataclass(frozen=True)
class Script:
    steps: tuple[Step, ...]
    loop: bool = False

    @property
    def duration_s(self) -> float:
        return sum(s.length_s for s in self.steps)

    @classmethod
    def parse(cls, text: str) -> Script:
        parts = [p.strip() for p in text.split(",") if p.strip()]
        loop = bool(parts) and parts[-1] == "loop"
        if loop:
            parts = parts[:-1]
        steps: list[Step] = []
        for part in parts:
            fields = part.split(":")
            kind = fields[0]
            if kind not in _KINDS:
                raise ScriptError(f"unknown step {kind!r} in {part!r}; known: {', '.join(_KINDS)}")
            try:
                nums = [float(f) for f in fields[1:]]
            except ValueError as e:
                raise ScriptError(f"bad number in {part!r}") from e
            want = _ARITY[kind]
            if not want[0] <= len(nums) <= want[1]:
                raise ScriptError(f"{part!r}: {kind} takes {want[0]}..{want[1]} numbers")
            if not all(math.isfinite(n) for n in nums) or nums[0] <= 0:
                raise ScriptError(f"{part!r}: duration must be > 0 and numbers finite")
            amp = nums[1] if len(nums) > 1 else 1.0
            amp_y = nums[2] if len(nums) > 2 else 0.0
            if kind != "stick" and not 0.0 <= amp <= 1.0:
                raise ScriptError(f"{part!r}: amplitude must be in [0, 1]")
            steps.append(Step(kind, nums[0], amp, amp_y))  # type: ignore[arg-type]
        if loop and not steps:
            raise ScriptError("'loop' needs at least one step")
        return cls(tuple(steps), loop)

    def done(self, t: float) -> bool:
        return not self.loop and t >= self.duration_s

    def state_at(self, t: float) -> StickState:
        """The clicker's state ``t`` seconds after the script started (idle after its end)."""
        total = self.duration_s
        if total <= 0.0 or t < 0.0:
            return StickState()
        if self.loop:
            t = math.fmod(t, total)
        for step in self.steps:
            if t < step.length_s:
                return _step_state(step, t)
            t -= step.length_s
        return StickState()


def _step_state(step: Step, t: float) -> StickState:
    if step.kind in ("press", "hold"):
        return StickState(buttons=wire.BUTTON_PRESS if t < step.duration_s else 0)
    phase = 2.0 * math.pi * t / step.duration_s
    a = step.amplitude
    if step.kind == "sweep_x":
        return StickState(joy_x=_to_wire(a * math.sin(phase)))
    if step.kind == "sweep_y":
        return StickState(joy_y=_to_wire(a * math.sin(phase)))
    if step.kind == "circle":
        return StickState(joy_x=_to_wire(a * math.cos(phase)), joy_y=_to_wire(a * math.sin(phase)))
    if step.kind == "stick":
        return StickState(joy_x=_to_wire(step.amplitude), joy_y=_to_wire(step.amplitude_y))
    return StickState()
