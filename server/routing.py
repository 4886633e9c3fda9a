"""Request routing: which handler serves each request type, and the rule a client must meet.

Services register their request models (``protocol`` wire models with a ``type`` literal) with a
handler and a :class:`Rule`. ``ClientSession`` looks the type up here and enforces the rule, so
adding a request never edits the session, and the set of state-changing requests is derived from
the registrations (:attr:`Router.state_changing`), never kept by hand.

A handler takes a :class:`Request` and returns a reply model, ``None`` (no reply), or an awaitable
of either (long work: the session runs it as a task and keeps reading). It raises
:class:`~protocol.errors.ProtocolError` for a typed refusal; any other exception becomes an
``internal`` error carrying a correlation id that is also in the log.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from enum import StrEnum
from typing import TYPE_CHECKING, Any, Generic, TypeVar

from pydantic import BaseModel

if TYPE_CHECKING:
    from server.session import ClientSession


class Rule(StrEnum):
    """Who may send a request."""

    any = "any"  # every client, viewers included (queries)
    operator = "operator"  # the operator role (changes shared state)
    lease_holder = "lease_holder"  # the operator holding the control lease (moves things)


M = TypeVar("M", bound=BaseModel)


@dataclass(frozen=True)
class Request(Generic[M]):
    """One request as a handler sees it: the validated message and the session that sent it."""

    msg: M
    session: ClientSession
    stamp: float  # daemon clock at receipt

    @property
    def id(self) -> int | None:
        rid = getattr(self.msg, "id", None)
        return rid if isinstance(rid, int) else None


Reply = BaseModel | None
Handler = Callable[[Request[Any]], Reply | Awaitable[Reply]]


@dataclass(frozen=True)
class Route:
    kind: str
    model: type[BaseModel]
    handler: Handler
    rule: Rule
    owner: str  # the service (or "core") that registered it
    since_minor: int = 0  # the protocol minor of its family: older sessions get unknown_type


def message_type(model: type[BaseModel]) -> str:
    """The ``type`` literal of a wire model (its discriminator)."""
    field = getattr(model, "model_fields", {}).get("type")
    if field is None or not isinstance(field.default, str):
        raise TypeError(f"{model.__name__} has no 'type' literal with a default")
    return field.default


class Router:
    def __init__(self) -> None:
        self._routes: dict[str, Route] = {}

    def register(
        self,
        model: type[BaseModel],
        handler: Handler,
        rule: Rule,
        *,
        owner: str = "core",
        since_minor: int = 0,
    ) -> Route:
        kind = message_type(model)
        old = self._routes.get(kind)
        if old is not None:
            raise ValueError(f"request {kind!r} is already served by {old.owner!r}")
        route = Route(kind, model, handler, Rule(rule), owner, since_minor)
        self._routes[kind] = route
        return route

    def unregister_owner(self, owner: str) -> None:
        for kind in [k for k, r in self._routes.items() if r.owner == owner]:
            del self._routes[kind]

    def route(self, kind: str) -> Route | None:
        return self._routes.get(kind)

    @property
    def routes(self) -> list[Route]:
        return list(self._routes.values())

    @property
    def state_changing(self) -> frozenset[str]:
        """Request types a viewer may not send: everything not registered with ``Rule.any``."""
        return frozenset(k for k, r in self._routes.items() if r.rule != Rule.any)

    def __repr__(self) -> str:
        return f"<Router {sorted(self._routes)}>"
