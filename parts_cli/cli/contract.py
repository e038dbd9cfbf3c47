"""`parts contract ...`: validate contracts, write their JSON Schema and field reference."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.markup import escape
from rich.table import Table
from rich.text import Text

from parts_cli.cli.common import console, handle_errors
from parts_cli.contract.load import FileCheck, ValidationReport, check_contract_files
from parts_cli.contract.reference import (
    REFERENCE_PATH,
    SCHEMA_PATH,
    contract_reference,
    contract_schema,
    write_atomically,
)
from parts_cli.errors import InputError, PartsRuntimeError
from parts_cli.writes import check_output, strict_json

contract_app = typer.Typer(
    help="Check contracts; generate their schema and reference.", no_args_is_help=True
)

CatalogueOption = Annotated[
    Path | None,
    typer.Option(
        "--catalogue",
        help="Check against this task catalogue (a TaskSpec as JSON) instead of the registry.",
    ),
]


@contract_app.command("validate")
@handle_errors
def validate_command(
    paths: Annotated[list[Path], typer.Argument(help="Contract files (YAML).", show_default=False)],
    json_output: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
    catalogue: CatalogueOption = None,
    backend: Annotated[
        str | None,
        typer.Option(
            "--backend",
            help="Check against the catalogue a robot server publishes (remote://HOST:PORT).",
        ),
    ] = None,
    token: Annotated[
        str | None,
        typer.Option("--token", envvar="PARTS_ROBOT_TOKEN", help="The robot server's token."),
    ] = None,
) -> None:
    """Check contracts: exit 0 when all are valid, 2 with one line per problem otherwise.

    Against the task registry by default, a saved catalogue (`--catalogue FILE`, as `parts
    robot catalogue URL --json` writes it), or a running robot server's (`--backend URL`)."""
    spec = None
    if catalogue is not None and backend is not None:
        raise InputError("--catalogue and --backend both name a catalogue: give one")
    if catalogue is not None:
        from parts_cli.catalogue import load_task_spec

        spec = load_task_spec(catalogue)
    if backend is not None:
        if not backend.startswith("remote://"):
            raise InputError(
                f"--backend {backend}: contracts are checked against a robot server's catalogue "
                "(remote://HOST:PORT); the sim's is the default"
            )
        from parts_cli.serve import fetch_catalogue

        spec = fetch_catalogue(backend, token)
    report = check_contract_files(list(paths), spec)
    if json_output:
        sys.stdout.write(strict_json(report.to_json(), indent=2) + "\n")
    else:
        render_report(report)
    if not report.ok:
        raise typer.Exit(2)


def render_report(report: ValidationReport) -> None:
    """A summary table per valid contract; one `file:line:col: field: what (hint)` line per problem."""
    for check in report.files:
        if check.ok:
            console.print(_summary_table(check))
    for problem in report.problems:
        typer.echo(problem.render(), err=True)
    valid = sum(check.ok for check in report.files)
    invalid = len(report.files) - valid
    if invalid:
        count = len(report.problems)
        typer.echo(
            f"{invalid} of {len(report.files)} contract file(s) invalid, {count} problem(s)",
            err=True,
        )
    else:
        console.print(f"[green]{valid} contract(s) valid[/]")


def _summary_table(check: FileCheck) -> Table:
    summary: dict[str, Any] = check.summary or {}
    title = Text.assemble(
        ("ok ", "bold green"),
        f"{check.path}: {summary['name']} ({summary['task']}/{summary['subtask']}, arm {summary['arm']})",
    )
    table = Table(title=title, title_justify="left", show_header=False, box=None, padding=(0, 2))
    table.add_column(style="bold cyan", no_wrap=True)
    table.add_column()
    correctable = "; ".join(
        f"{item['coordinate']} +/- {item['bound']:g} {_unit(item['unit'])}".rstrip()
        + (f", clip [{item['clip'][0]:g}, {item['clip'][1]:g}]" if item["clip"] else "")
        for item in summary["action"]
    )
    if summary["smoothing"]:
        correctable += f"; smoothing {summary['smoothing']:g}"
    rows = [
        ("entry", summary["entry"]),
        ("correctable", correctable),
        ("success", summary["success"]),
        ("budget", summary["budget"]),
        ("reset", summary["reset"]),
        ("evaluation", summary["evaluation"]),
        ("labels", summary["labels"]),
        ("compose", summary["compose"]),
    ]
    for name, value in rows:
        table.add_row(name, Text(value))
    return table


def _unit(unit: str) -> str:
    return "(normalised)" if unit == "1" else unit


def _write_or_check(path: Path, text: str, check: bool, what: str, default: Path) -> None:
    if check:
        again = f"parts contract {what}" + ("" if path == default else f" --out {path}")
        if path.is_dir():
            raise InputError(f"--out: {path} is a folder, not the {what} file")
        if not path.is_file():
            raise InputError(f"--out: {path} does not exist (write it with `{again}`)")
        try:
            current = path.read_text(encoding="utf-8")
        except UnicodeDecodeError as failure:
            raise InputError(
                f"--out: {path} is not UTF-8 text (byte {failure.start}); rewrite it with `{again}`"
            ) from None
        except OSError as failure:
            raise InputError(f"--out: cannot read {path}: {failure.strerror}") from None
        if current != text:
            raise PartsRuntimeError(f"{path} is out of date; run `{again}`")
        console.print(f"[green]{escape(str(path))} is up to date[/]")
        return
    check_output(path, "--out")
    write_atomically(path, text)
    console.print(f"[green]wrote[/] {escape(str(path))}")


@contract_app.command("schema")
@handle_errors
def schema_command(
    out: Annotated[
        Path, typer.Option("--out", help="Where to write the JSON Schema.")
    ] = SCHEMA_PATH,
    check: Annotated[
        bool, typer.Option("--check", help="Only check the file is up to date.")
    ] = False,
) -> None:
    """Write the contract JSON Schema generated from the pydantic models (for YAML editors)."""
    _write_or_check(out, contract_schema(), check, "schema", SCHEMA_PATH)


@contract_app.command("docs")
@handle_errors
def docs_command(
    out: Annotated[
        Path, typer.Option("--out", help="Where to write the field reference.")
    ] = REFERENCE_PATH,
    check: Annotated[
        bool, typer.Option("--check", help="Only check the file is up to date.")
    ] = False,
) -> None:
    """Write the contract field reference (Markdown) generated from the model docstrings."""
    _write_or_check(out, contract_reference(), check, "docs", REFERENCE_PATH)


def register(app: typer.Typer) -> None:
    """Add `parts contract ...` to the `parts` app."""
    app.add_typer(contract_app, name="contract")
