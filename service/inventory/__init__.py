"""Perishable-inventory ordering: ``POST /order``, ``POST /webhooks/sales``, KPIs."""
