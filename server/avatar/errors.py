"""Typed errors of the avatar math.

Every error carries the figures that made the input unusable in ``figures`` (a plain dict of
floats and ints), so a service can show them without parsing the message.
"""

from __future__ import annotations


class AvatarError(ValueError):
    """Base of every error raised by ``server.avatar``."""

    def __init__(self, message: str, **figures: float | int) -> None:
        super().__init__(message)
        self.figures: dict[str, float | int] = dict(figures)

    def __reduce__(self) -> tuple[object, ...]:  # picklable: may be raised in a worker process
        return (_rebuild, (type(self), str(self), self.figures))


def _rebuild(cls: type[AvatarError], message: str, figures: dict[str, float | int]) -> AvatarError:
    return cls(message, **figures)


class InvalidInput(AvatarError):
    """Wrong shape, NaN or infinity, a non-rigid pose, a non-unit quaternion, an unknown joint."""


class DegenerateInput(AvatarError):
    """Finite input whose geometry admits no answer (a wrist on the shoulder, a pole along the
    arm, ...)."""
