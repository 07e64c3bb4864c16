"""HTTP endpoints of the bandit domain."""

from __future__ import annotations

import re
from typing import Annotated, Literal

import orjson
from fastapi import APIRouter, Depends, Path, Query, Request, Response
from sqlalchemy.orm import Session, sessionmaker
from starlette.concurrency import run_in_threadpool

from caldec.service.bandits import events, refit, rewards, service
from caldec.service.bandits.metrics import DECISIONS
from caldec.service.bandits.runtime import Registry
from caldec.service.bandits.schemas import (
    ChooseArmRequest,
    ChooseArmResponse,
    ModelVersionOut,
    PolicyCreate,
    PolicyOut,
    RefitAttemptOut,
    RefitOut,
    RewardRequest,
    RewardResponse,
)
from caldec.service.core.deps import (
    AdminKey,
    CoordinationDep,
    FeedbackKey,
    PageDep,
    ReadKey,
    SessionFactoryDep,
    SettingsDep,
    Signed,
    check_policy,
    decide_key,
)
from caldec.service.core.errors import Conflict, InvalidInput, NotFound
from caldec.service.core.group_commit import GroupCommitter
from caldec.service.core.schemas import NAME_PATTERN

router = APIRouter()
bench_router = APIRouter(tags=["bench"])


# async: FastAPI would run plain functions in its thread pool, one hop per dependency
async def _registry(request: Request) -> Registry:
    registry: Registry = request.app.state.registry
    return registry


RegistryDep = Annotated[Registry, Depends(_registry)]


# a policy name in a path: the same pattern as at creation (so NUL, control characters and
# slashes never reach the database), else 404 like any unknown policy
PolicyName = Annotated[str, Path(min_length=1, max_length=200)]
_NAME = re.compile(NAME_PATTERN)


def _known_name(name: str) -> str:
    if len(name) > 100 or not _NAME.fullmatch(name):
        raise NotFound("unknown policy (names are 1-100 of A-Z a-z 0-9 _ . : -)")
    return name


# OpenAPI links: what a client (and the stateful fuzz test) does next with a response
_POLICY_LINKS = {
    201: {
        "description": "The policy, created",
        "links": {
            "ChooseArm": {
                "operationId": "choose_arm_choose_arm_post",
                "requestBody": {"policy": "$response.body#/name"},
            },
            "GetPolicy": {
                "operationId": "get_policy_policies__name__get",
                "parameters": {"name": "$response.body#/name"},
            },
            "GetVersions": {
                "operationId": "get_versions_policies__name__versions_get",
                "parameters": {"name": "$response.body#/name"},
            },
            "Refit": {
                "operationId": "refit_policy_policies__name__refit_post",
                "parameters": {"name": "$response.body#/name"},
            },
        },
    }
}
_DECISION_LINKS = {
    200: {
        "description": "The chosen arm, logged",
        "links": {
            "Reward": {
                "operationId": "reward_webhook_webhooks_reward_post",
                "requestBody": {"event_id": "$response.body#/event_id"},
            }
        },
    }
}


@router.post(
    "/policies",
    status_code=201,
    response_model=PolicyOut,
    tags=["policies"],
    responses=_POLICY_LINKS,  # type: ignore[arg-type]
)
def create_policy(
    body: PolicyCreate,
    factory: SessionFactoryDep,
    registry: RegistryDep,
    settings: SettingsDep,
    key: AdminKey,
) -> PolicyOut:
    """Create a LinUCB or CalLinUCB policy (409 ``quota_exceeded`` past the quotas)."""
    check_policy(key, body.name)
    return service.create_policy(
        factory,
        registry,
        body,
        max_policies=settings.max_policies,
        max_model_bytes=settings.max_model_bytes,
        max_blob_bytes=settings.max_blob_bytes,
    )


@router.get("/policies", response_model=list[PolicyOut], tags=["policies"])
def list_policies(
    page: PageDep,
    factory: SessionFactoryDep,
    registry: RegistryDep,
    key: ReadKey,
    archived: Annotated[bool, Query()] = False,
) -> list[PolicyOut]:
    """A page of the policies (that the key may use; archived ones too with ``archived=true``),
    by creation; the next page's cursor is in ``X-Next-Cursor`` (and ``Link``) while there are
    more (a page may hold fewer than ``limit``)."""
    allowed = None if key is None else key.policies
    policies, cursor = service.list_policies(
        factory, registry, after=page.after, limit=page.size, allowed=allowed, archived=archived
    )
    page.follow(cursor)
    return policies


@router.get("/policies/{name}", response_model=PolicyOut, tags=["policies"])
def get_policy(
    name: PolicyName, factory: SessionFactoryDep, registry: RegistryDep, key: ReadKey
) -> PolicyOut:
    """One policy's configuration, model version, counts and latest calibration metrics."""
    check_policy(key, _known_name(name))
    return service.policy_out(factory, registry, name)


@router.get("/policies/{name}/versions", response_model=list[ModelVersionOut], tags=["policies"])
def get_versions(
    name: PolicyName,
    page: PageDep,
    factory: SessionFactoryDep,
    registry: RegistryDep,
    key: ReadKey,
    order: Annotated[Literal["asc", "desc"], Query()] = "asc",
) -> list[ModelVersionOut]:
    """A page of a policy's stored model versions with their refit metrics (cursor paging as
    for ``GET /policies``). ``order=desc``: the newest first, and the next page (``after`` the
    cursor) holds the versions below it."""
    check_policy(key, _known_name(name))
    versions, cursor = service.list_versions(
        factory, registry, name, after=page.after, limit=page.size, newest_first=order == "desc"
    )
    page.follow(cursor)
    return versions


@router.post("/policies/{name}/refit", response_model=RefitOut, tags=["policies"])
def refit_policy(
    name: PolicyName,
    factory: SessionFactoryDep,
    registry: RegistryDep,
    key: AdminKey,
    settings: SettingsDep,
) -> RefitOut:
    """Refit the recalibrator now on the logged rewards (409 if it cannot be refit yet); a
    request while a refit of the policy runs joins it."""
    check_policy(key, _known_name(name))
    runtime = service.get_runtime(registry, name)
    result = refit.run_refit(factory, runtime, settings.max_blob_bytes)
    return RefitOut(
        policy=name,
        accepted=result.accepted,
        model_version=result.model_version,
        detail=result.detail,
        metrics=result.metrics,
    )


@router.get("/policies/{name}/refits", response_model=list[RefitAttemptOut], tags=["policies"])
def get_refits(
    name: PolicyName, page: PageDep, factory: SessionFactoryDep, key: ReadKey
) -> list[RefitAttemptOut]:
    """A page of the policy's refit attempts, accepted or rejected, the newest first, each with
    the version serving after it and the held-out calibration error before and of the
    candidate (cursor paging as for ``GET /policies``)."""
    check_policy(key, _known_name(name))
    attempts, cursor = service.list_refits(factory, name, after=page.after, limit=page.size)
    page.follow(cursor)
    return attempts


@router.post(
    "/choose-arm",
    response_model=ChooseArmResponse,
    tags=["decisions"],
    responses=_DECISION_LINKS,  # type: ignore[arg-type]
)
async def choose_arm(body: ChooseArmRequest, request: Request) -> ChooseArmResponse | Response:
    """Score every arm, choose one, and log the decision before answering. A retry with the
    same ``event_id`` and request answers the stored decision (``X-Caldec-Replayed: true``)."""
    # the hot path: the key check and state are read inline, not through FastAPI
    # dependencies, which cost more than the decision itself (docs/load)
    check_policy(await decide_key(request), body.policy)
    state = request.app.state
    factory: sessionmaker[Session] = state.session_factory
    registry: Registry = state.registry
    committer: GroupCommitter | None = state.decision_log
    if committer is None:
        try:
            return await run_in_threadpool(service.choose_arm, factory, registry, body)
        except service.Replayed as replay:
            return Response(
                orjson.dumps(replay.answer), media_type="application/json", headers=_REPLAYED
            )
    runtime = registry.get(body.policy)
    try:
        if runtime is None or not runtime.lock.acquire(blocking=False):
            # a policy to load, or a model being swapped: wait off the event loop
            row, answer = await run_in_threadpool(service.decide, registry, body)
        else:
            try:  # uncontended: scoring takes tens of microseconds, do it here
                row, answer = service.decide(registry, body)
            finally:
                runtime.lock.release()
    except (Conflict, InvalidInput):
        # a retry of a logged request answers the stored decision whatever changed since
        earlier = await run_in_threadpool(service.replay_after_refusal, factory, registry, body)
        if earlier is None:
            raise
        return Response(orjson.dumps(earlier), media_type="application/json", headers=_REPLAYED)
    try:
        await committer.write(row)
    except Conflict:
        if body.event_id is None:
            raise
        # a retry of a logged request gets the stored decision; another request, the 409
        stored = await run_in_threadpool(events.stored_answer, factory, row)
        return Response(orjson.dumps(stored), media_type="application/json", headers=_REPLAYED)
    DECISIONS.labels(body.policy, answer["arm"]).inc()
    # the answer is built from model outputs of known types: sent as is, not re-validated
    return Response(orjson.dumps(answer), media_type="application/json")


_REPLAYED = {"X-Caldec-Replayed": "true"}


@router.post("/webhooks/reward", response_model=RewardResponse, tags=["decisions"])
def reward_webhook(
    body: RewardRequest,
    factory: SessionFactoryDep,
    registry: RegistryDep,
    coordination: CoordinationDep,
    settings: SettingsDep,
    key: FeedbackKey,
    _signed: Signed,
) -> RewardResponse:
    """Record one reward or a batch (all or nothing); idempotent per event and ``reward_id``.

    What is learned depends on the policy's reward window (README, "Reward windows"): each
    result says recorded, pending (summed when the window closes), late (logged, not learned)
    or duplicate.
    """
    allowed = None if key is None else key.policies
    return rewards.record_rewards(
        factory,
        registry,
        coordination,
        body.items(),
        settings.max_batch_events,
        allowed,
        max_parts=settings.max_reward_parts,
        max_blob_bytes=settings.max_blob_bytes,
    )


@bench_router.post("/bench/parse", response_model=ChooseArmResponse)
async def parse_only(body: ChooseArmRequest) -> ChooseArmResponse:
    """The load benchmark's ceiling: the /choose-arm body parsed by the same model, no work.
    Served only with ``CALDEC_BENCH_ENDPOINTS=true``."""
    return ChooseArmResponse(
        event_id=body.event_id or "bench", arm="", probability=1.0, model_version=0, scores=[]
    )
