"""``caldec data fetch``: download a public dataset that no package ships (needs the network)."""

from __future__ import annotations

from pathlib import Path

import typer

from caldec.service.core.settings import Settings

data_app = typer.Typer(help="Datasets: fetch the public UCI sources.", no_args_is_help=True)


@data_app.command("fetch")
def data_fetch(
    name: str = typer.Argument(..., help="covertype, census, adult, shuttle or letter"),
    data_dir: Path | None = typer.Option(None, help="where to save it (default CALDEC_DATA_DIR)"),
) -> None:
    """Download NAME into the data folder as NAME.csv.gz with a 'label' column."""
    from caldec.experiments.datasets import fetch_public
    from caldec.models.errors import ModelError

    try:
        path = fetch_public(name, data_dir or Settings().data_dir)
    except ModelError as exc:
        typer.echo(str(exc), err=True)
        raise typer.Exit(1) from exc
    typer.echo(f"wrote {path}")
