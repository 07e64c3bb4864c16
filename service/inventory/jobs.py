"""The inventory domain's background job (``service/core/worker.py`` runs it): refit the demand
model's recalibrators when enough sales outcomes arrived (single mode, or the elected learner,
which counts the outcomes every worker logged); a follower loads the version the learner made.
"""

from __future__ import annotations

from sqlalchemy.orm import Session, sessionmaker

from caldec.service.core.coordination import Coordination
from caldec.service.inventory.runtime import InventoryRuntime, sync_version


class InventoryJob:
    name = "inventory"

    def __init__(
        self,
        factory: sessionmaker[Session],
        runtime: InventoryRuntime,
        coordination: Coordination,
    ) -> None:
        self.factory = factory
        self.runtime = runtime
        self.elected = coordination.elected

    def role_changed(self, learner: bool) -> None:
        """Nothing to reload: a learner counts the logged outcomes on its next pass."""

    def run(self, learner: bool) -> None:
        if self.elected and not learner:
            sync_version(self.factory, self.runtime)
            return
        if self.runtime.forecaster is None:  # nothing to refit (and the planner not imported)
            return
        from caldec.service.inventory.refit import refit_if_due

        if not self.elected:
            refit_if_due(self.factory, self.runtime)
        else:
            refit_if_due(self.factory, self.runtime, count_logged=True)
