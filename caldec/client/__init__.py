"""``caldec.client``: a typed Python client for the caldec service, blocking (``Client``) or
asyncio (``AsyncClient``), on httpx, with safe retries, webhook signing and typed errors.

It needs only httpx (``pip install .`` without extras brings it): it imports nothing of
the server.

>>> from caldec.client import Client  # doctest: +SKIP
>>> with Client("http://127.0.0.1:8000") as caldec:  # doctest: +SKIP
...     decision = caldec.choose_arm("banner", context=[0.1] * 8)
...     caldec.reward(decision.event_id, 1.0)
"""

from caldec.client._async import AsyncClient
from caldec.client._sync import Client
from caldec.client._wire import (
    ArmScore,
    BadRequest,
    CaldecError,
    Conflict,
    ConnectionFailed,
    Decision,
    Forbidden,
    InvalidInput,
    NotFound,
    PayloadTooLarge,
    RewardAck,
    RewardResult,
    ServerError,
    Unauthorized,
    Unavailable,
    sign,
)

__all__ = [
    "ArmScore",
    "AsyncClient",
    "BadRequest",
    "CaldecError",
    "Client",
    "Conflict",
    "ConnectionFailed",
    "Decision",
    "Forbidden",
    "InvalidInput",
    "NotFound",
    "PayloadTooLarge",
    "RewardAck",
    "RewardResult",
    "ServerError",
    "Unauthorized",
    "Unavailable",
    "sign",
]
