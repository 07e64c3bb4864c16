"""Demo policies that ``make run`` creates so the curl session in the README works at once."""

from __future__ import annotations

from sqlalchemy.orm import Session, sessionmaker

from caldec.service.bandits import repository, service
from caldec.service.bandits.runtime import Registry
from caldec.service.bandits.schemas import PolicyCreate

DEMO_POLICIES = (
    PolicyCreate(name="demo-linucb", algorithm="linucb", arms=["a", "b", "c"], n_features=8),
    PolicyCreate(name="demo-callinucb", algorithm="callinucb", arms=["a", "b", "c"], n_features=8),
)


def seed_demo(factory: sessionmaker[Session]) -> list[str]:
    """Create the demo policies that do not exist yet; returns the names created."""
    created = []
    registry = Registry()
    for spec in DEMO_POLICIES:
        with factory() as session:
            exists = repository.policy_by_name(session, spec.name) is not None
        if not exists:
            service.create_policy(factory, registry, spec)
            created.append(spec.name)
    return created
