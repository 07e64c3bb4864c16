"""The auth domain's part of the app: the key checker every request's middleware asks."""

from __future__ import annotations

import logging

from fastapi import FastAPI

from caldec.service.auth.keys import KeyChecker
from caldec.service.core.startup import DomainStart, Shared

log = logging.getLogger("caldec")


def start(app: FastAPI, shared: Shared) -> DomainStart:
    settings = shared.settings
    app.state.key_checker = KeyChecker(shared.factory, settings.key_cache_seconds)
    if settings.auth == "open":
        log.warning(
            "auth is OPEN: every endpoint answers without an API key (local development); "
            "set CALDEC_AUTH=keys and create keys with `caldec keys create` in production"
        )
    else:
        log.info(
            "auth: API keys required (%s)",
            "webhooks signed" if settings.webhook_secret else "webhooks unsigned",
        )
    return DomainStart()
