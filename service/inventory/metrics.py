"""The inventory domain's Prometheus counters (on ``service.core.metrics.REGISTRY``)."""

from __future__ import annotations

from prometheus_client import Counter

from caldec.service.core.metrics import REGISTRY

ORDERS = Counter("caldec_orders", "Orders served and logged.", ["planner"], registry=REGISTRY)
SALES = Counter("caldec_sales", "Sales outcomes received.", ["status"], registry=REGISTRY)
