"""HTTP endpoints of a policy's lifecycle: arms added and retired, rollback, reset, archive."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path
from pydantic import Field

from caldec.service.bandits import arms, lifecycle
from caldec.service.bandits.router import _NAME, PolicyName, RegistryDep, _known_name
from caldec.service.bandits.schemas import ArmCreate, ArmDescribe, PolicyOut
from caldec.service.core.deps import AdminKey, SessionFactoryDep, SettingsDep, check_policy
from caldec.service.core.errors import NotFound
from caldec.service.core.schemas import Strict

router = APIRouter()


class RollbackRequest(Strict):
    # the stored model version to serve again (GET /policies/{name}/versions lists them)
    version: Annotated[int, Field(ge=1, le=2**31 - 1, strict=True)]


@router.post("/policies/{name}/rollback", response_model=PolicyOut, tags=["policies"])
def rollback_policy(
    name: PolicyName,
    body: RollbackRequest,
    factory: SessionFactoryDep,
    registry: RegistryDep,
    key: AdminKey,
    settings: SettingsDep,
) -> PolicyOut:
    """Serve an earlier stored model version again, as a new version (history is kept). The
    rewards logged since that version stay in the log but are not learned; see the README,
    "Rollback and reset"."""
    check_policy(key, _known_name(name))
    return lifecycle.rollback(factory, registry, name, body.version, budget=settings.max_blob_bytes)


@router.post("/policies/{name}/archive", response_model=PolicyOut, tags=["policies"])
def archive_policy(
    name: PolicyName, factory: SessionFactoryDep, registry: RegistryDep, key: AdminKey
) -> PolicyOut:
    """Stop serving decisions (``/choose-arm`` is 409); the log, the model and rewards for
    earlier decisions stay. Left out of ``GET /policies`` unless ``?archived=true``."""
    check_policy(key, _known_name(name))
    return lifecycle.archive(factory, registry, name, archived=True)


@router.post("/policies/{name}/unarchive", response_model=PolicyOut, tags=["policies"])
def unarchive_policy(
    name: PolicyName, factory: SessionFactoryDep, registry: RegistryDep, key: AdminKey
) -> PolicyOut:
    """Serve decisions again."""
    check_policy(key, _known_name(name))
    return lifecycle.archive(factory, registry, name, archived=False)


@router.post("/policies/{name}/reset", response_model=PolicyOut, tags=["policies"])
def reset_policy(
    name: PolicyName,
    factory: SessionFactoryDep,
    registry: RegistryDep,
    key: AdminKey,
    settings: SettingsDep,
) -> PolicyOut:
    """Serve a fresh model (every arm's prior), as a new version; the log is kept."""
    check_policy(key, _known_name(name))
    return lifecycle.reset(factory, registry, name, budget=settings.max_blob_bytes)


@router.post("/policies/{name}/arms", response_model=PolicyOut, status_code=201, tags=["policies"])
def add_arm(
    name: PolicyName,
    body: ArmCreate,
    factory: SessionFactoryDep,
    registry: RegistryDep,
    key: AdminKey,
    settings: SettingsDep,
) -> PolicyOut:
    """Add an arm to a live policy (it starts from the prior; the others keep what they
    learned; a hybrid policy's is scored from its ``features`` through the shared part), or
    bring back a retired one. Stored as a new model version."""
    check_policy(key, _known_name(name))
    return arms.add_arm(
        factory, registry, name, body.arm, features=body.features, budget=settings.max_blob_bytes
    )


@router.put("/policies/{name}/arms/{arm}/features", response_model=PolicyOut, tags=["policies"])
def describe_arm(
    name: PolicyName,
    arm: Annotated[str, Path(min_length=1, max_length=200)],
    body: ArmDescribe,
    factory: SessionFactoryDep,
    registry: RegistryDep,
    key: AdminKey,
    settings: SettingsDep,
) -> PolicyOut:
    """Describe a hybrid policy's arm by new features: its rewards so far are re-read through
    them, and later scores use them. Stored as a new model version."""
    check_policy(key, _known_name(name))
    return arms.describe_arm(
        factory, registry, name, _known_arm(arm), body.features, budget=settings.max_blob_bytes
    )


@router.delete("/policies/{name}/arms/{arm}", response_model=PolicyOut, tags=["policies"])
def retire_arm(
    name: PolicyName,
    arm: Annotated[str, Path(min_length=1, max_length=200)],
    factory: SessionFactoryDep,
    registry: RegistryDep,
    key: AdminKey,
) -> PolicyOut:
    """Retire an arm: never chosen again; its history and pending rewards are kept."""
    check_policy(key, _known_name(name))
    return arms.retire_arm(factory, registry, name, _known_arm(arm))


def _known_arm(arm: str) -> str:
    """``arm`` if it can be an arm's name, else the 404 an unknown arm gets."""
    if len(arm) > 100 or not _NAME.fullmatch(arm):
        raise NotFound("unknown arm (names are 1-100 of A-Z a-z 0-9 _ . : -)")
    return arm
