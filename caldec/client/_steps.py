"""How an endpoint is driven: a generator that yields what it needs done (a ``Send``, or
seconds to sleep before a retry) and is sent back what came of it; ``endpoint`` marks one, and
each client class gets a real method made from it, blocking or awaiting."""

from __future__ import annotations

import inspect
from collections.abc import Callable, Coroutine, Generator
from typing import Any, Concatenate, Generic, NamedTuple, ParamSpec, TypeVar, overload

import httpx

P = ParamSpec("P")
T = TypeVar("T")


class Send(NamedTuple):
    """One attempt at a request, as ``httpx.Client.request`` takes it."""

    method: str
    path: str
    content: bytes | None
    params: dict[str, Any] | None
    headers: dict[str, str]

    @property
    def args(self) -> tuple[str, str]:
        return self.method, self.path

    @property
    def kwargs(self) -> dict[str, Any]:
        return {"content": self.content, "params": self.params, "headers": self.headers}


Step = Send | float  # a request to send, or seconds to sleep
Outcome = httpx.Response | httpx.TransportError | None  # None: the sleep is over
Steps = Generator[Step, Outcome, T]
JSON = dict[str, Any]


class Blocking:
    """A client that runs each step as it comes (``Client``)."""


class Awaiting:
    """A client that awaits each step (``AsyncClient``)."""


class endpoint(Generic[P, T]):  # noqa: N801  (used as a decorator)
    """Marks a steps generator as an endpoint. Each client class gets a real method made from
    it (``Endpoints.__init_subclass__``): a blocking one on a ``Blocking`` client, a coroutine
    function on an ``Awaiting`` one. The overloads tell type checkers the same."""

    def __init__(self, steps: Callable[Concatenate[Any, P], Steps[T]]) -> None:
        self.steps = steps
        self.__doc__ = steps.__doc__

    @overload
    def __get__(self, client: None, owner: type) -> endpoint[P, T]: ...
    @overload
    def __get__(self, client: Blocking, owner: type) -> Callable[P, T]: ...
    @overload
    def __get__(self, client: Awaiting, owner: type) -> Callable[P, Coroutine[Any, Any, T]]: ...
    def __get__(self, client: Any, owner: type) -> Any:
        if client is None:
            return self
        raise TypeError(f"{owner.__name__} is neither Blocking nor Awaiting")

    def method(self, owner: type, name: str) -> Callable[..., Any]:
        """The method ``owner`` serves this endpoint with: it drives the steps, blocking or
        awaiting, and reads as the endpoint (name, docstring, signature, annotations)."""
        steps = self.steps

        async def awaiting(client: Any, *args: Any, **kwargs: Any) -> Any:
            return await client._drive(steps(client, *args, **kwargs))

        def blocking(client: Any, *args: Any, **kwargs: Any) -> Any:
            return client._drive(steps(client, *args, **kwargs))

        method: Callable[..., Any] = awaiting if issubclass(owner, Awaiting) else blocking

        signature = inspect.signature(steps)
        answer = str(signature.return_annotation).removeprefix("Steps[").removesuffix("]")
        method.__name__, method.__qualname__ = name, f"{owner.__name__}.{name}"
        method.__doc__, method.__module__ = steps.__doc__, owner.__module__
        method.__annotations__ = {**steps.__annotations__, "return": answer}
        method.__signature__ = signature.replace(return_annotation=answer)  # type: ignore[attr-defined]
        return method
