"""``caldec export``, ``caldec import`` and ``caldec ope``: logs in and out, and off-policy
evaluation of candidate settings on them."""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import typer

from caldec.cli.common import database, fail

FORMAT_HELP = "dsjson (Vowpal Wabbit), obp (Open Bandit Pipeline arrays) or obd (OBD's CSV)"


@contextmanager
def _clean_errors() -> Iterator[None]:
    from pydantic import ValidationError
    from sqlalchemy.exc import DBAPIError

    from caldec.models.errors import ModelInputError
    from caldec.service.core.errors import ServiceError

    try:
        yield
    except ModelInputError as exc:
        raise fail(str(exc)) from exc
    except ServiceError as exc:
        raise fail(exc.message) from exc
    except DBAPIError as exc:
        first = str(exc.orig).splitlines()[0] if exc.orig is not None else type(exc).__name__
        raise fail(f"database error: {first} (is it migrated? caldec migrate)", 1) from exc
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc']) or 'value'}: {e['msg']}" for e in exc.errors()
        )
        raise fail(problems) from exc


def _time(value: str | None, what: str) -> datetime | None:
    if value is None:
        return None
    try:
        moment = datetime.fromisoformat(value)
    except ValueError as exc:
        raise fail(f"--{what} must be an ISO date or time, got {value!r}") from exc
    return moment if moment.tzinfo is not None else moment.replace(tzinfo=UTC)


def export_command(
    policy: str = typer.Option(..., help="policy name"),
    format: str = typer.Option("dsjson", help="dsjson or obp"),  # noqa: A002
    out: Path = typer.Option(..., help="file: .jsonl (lines), or .npz / .parquet for obp"),
    start: str | None = typer.Option(None, "--from", help="first decision time (ISO)"),
    end: str | None = typer.Option(None, "--to", help="decisions before this time (ISO)"),
) -> None:
    """Write a policy's rewarded rounds to a file VW or OBP reads (constant memory)."""
    from caldec.service.bandits import export, export_files

    since, until = _time(start, "from"), _time(end, "to")
    suffix = out.suffix.lower()
    if format not in export.FORMATS:
        raise fail(f"unknown log format {format!r} (one of {', '.join(export.FORMATS)})")
    if suffix in (".npz", ".parquet") and format != "obp":
        raise fail(f"{suffix} files hold OBP arrays: use --format obp")
    if suffix not in (".jsonl", ".json", ".npz", ".parquet"):
        raise fail("--out must end in .jsonl, .json, .npz or .parquet")
    with _clean_errors(), database() as factory:
        shape = export.policy_shape(factory, policy)
        out.parent.mkdir(parents=True, exist_ok=True)
        logged = export_files.LogRange(factory, shape, since, until)
        if suffix == ".npz":
            n = export_files.write_npz(logged, out)
        elif suffix == ".parquet":
            n = export_files.write_parquet(logged, out)
        else:
            n = 0
            with out.open("wb") as handle:
                for line in export.lines(factory, shape, format, since, until):
                    handle.write(line)
                    n += 1
    typer.echo(json.dumps({"policy": policy, "format": format, "rounds": n, "out": str(out)}))


def _candidates(value: str) -> list[dict[str, Any]]:
    path = Path(value)
    text = path.read_text() if path.is_file() else value
    try:
        parsed = json.loads(text)
    except json.JSONDecodeError as exc:
        raise fail(f"--candidates must be JSON or a JSON file ({exc.msg})") from exc
    return parsed if isinstance(parsed, list) else [parsed]


def ope_command(
    candidates: str = typer.Option(
        ..., help='JSON list of candidates (or a file): [{"name": ..., "algorithm": ...}]'
    ),
    log: Path | None = typer.Option(None, help="a log file (else --policy's log)"),
    format: str = typer.Option("dsjson", help=FORMAT_HELP),  # noqa: A002
    policy: str | None = typer.Option(None, help="evaluate on this policy's log"),
    start: str | None = typer.Option(None, "--from", help="policy log: first decision time"),
    end: str | None = typer.Option(None, "--to", help="policy log: decisions before this time"),
    out: Path = typer.Option(Path("results/ope"), help="folder for results.json/.md, ope.png"),
    resamples: int = typer.Option(500, min=10, max=10_000, help="bootstrap resamples"),
    level: float = typer.Option(0.95, min=0.5, max=0.999, help="interval level"),
    seed: int = typer.Option(0, min=0),
) -> None:
    """Estimate candidate policies' values on logged data: DM, IPS, SNIPS and DR with
    bootstrap intervals and effective sample sizes."""
    from rich.progress import Progress

    from caldec.experiments.ope import report
    from caldec.models.ope.logs import read_log
    from caldec.service.bandits.evaluation import EvaluationRequest, evaluate_log

    if (log is None) == (policy is None):
        raise fail("give exactly one of --log FILE or --policy NAME")
    with _clean_errors():
        request = EvaluationRequest(
            candidates=_candidates(candidates),  # type: ignore[arg-type]
            bootstrap_resamples=resamples,
            level=level,
            seed=seed,
        )
        if log is not None:
            logged = read_log(log, format)
            source = str(log)
        else:
            from caldec.service.bandits import export

            with database() as factory:
                shape = export.policy_shape(factory, str(policy))
                logged = export.bandit_log(factory, shape, _time(start, "from"), _time(end, "to"))
            source = f"policy {policy}"
        with Progress(transient=True) as bar:
            task = bar.add_task("candidates", total=len(request.candidates) * logged.n)
            done: dict[str, int] = {}

            def step(name: str, i: int) -> None:
                done[name] = i
                bar.update(task, completed=sum(done.values()))

            result = evaluate_log(logged, request, step)
        result["source"] = source
    report.write(result, out, title=f"Off-policy evaluation of {source}")
    typer.echo((out / "results.md").read_text())
    for note in result["notes"]:
        typer.echo(f"note: {note}", err=True)


def import_command(
    log: Path = typer.Option(..., help="the log file"),
    format: str = typer.Option("dsjson", help=FORMAT_HELP),  # noqa: A002
    policy: str = typer.Option(..., help="policy to warm-start (or create, with --create)"),
    create: bool = typer.Option(False, help="create the policy from the log's shape"),
    algorithm: str = typer.Option("callinucb", help="--create: linucb or callinucb"),
    params: str = typer.Option("{}", help='--create: JSON policy parameters, e.g. {"alpha": 0.5}'),
    event_prefix: str = typer.Option("", help="prefix for the log's event ids"),
) -> None:
    """Append a log's rounds to a policy (its propensities kept), creating it if asked; a
    running server learns them within CALDEC_SYNC_INTERVAL_SECONDS. Every round is held to
    the API's rules and a bad one refuses the whole file (one line naming its line or row);
    the file is read in chunks, in constant memory."""
    from caldec.models.ope.logs import open_log
    from caldec.service.bandits.importer import arm_names, import_log
    from caldec.service.bandits.schemas import PolicyCreate
    from caldec.service.core.settings import Settings

    with _clean_errors():
        logged = open_log(log, format)
        shape = logged.shape  # one pass over the file: its actions, features and rounds
        body = None
        if create:
            try:
                extra = json.loads(params)
            except json.JSONDecodeError as exc:
                raise fail(f"--params must be a JSON object ({exc.msg})") from exc
            if not isinstance(extra, dict):
                raise fail("--params must be a JSON object")
            body = PolicyCreate(
                name=policy,
                algorithm=algorithm,  # type: ignore[arg-type]
                arms=arm_names(shape),
                n_features=shape.n_features,
                **extra,
            )
        settings = Settings()
        with database() as factory:
            result = import_log(
                factory,
                logged,
                policy,
                create=body,
                event_prefix=event_prefix,
                max_policies=settings.max_policies,
                max_model_bytes=settings.max_model_bytes,
            )
    typer.echo(json.dumps(result.__dict__))
