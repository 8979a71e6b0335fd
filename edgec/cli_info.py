"""The listing commands of ``edgec``: ``passes``, ``targets`` and ``models`` (what can be named).

Registered on the ``edgec`` group by :mod:`edgec.cli`.
"""

from __future__ import annotations

import click
from rich.console import Console
from rich.table import Table

from edgec.errors import OptionError


def _registry(ctx: click.Context):
    from edgec.registry import default_registry

    return default_registry(ctx.obj["blocked"])


def _console() -> Console:
    from edgec.cli import console

    return console


@click.command()
@click.pass_context
def passes(ctx: click.Context) -> None:
    """List the registered passes: kind, package, ordering, options (type = default)."""
    from edgec.pipeline import describe_options

    console = _console()
    registry = _registry(ctx)
    for name, cls in sorted(registry.passes.items()):
        console.print(
            f"[bold]{name}[/bold]  {cls.kind}  ({registry.info[('pass', name)].distribution})",
            soft_wrap=True,
            highlight=False,
        )
        console.print(f"    {cls.summary()}", soft_wrap=True, highlight=False, markup=False)
        order = "; ".join(f"{k} {', '.join(v)}" for k, v in (("after", cls.after), ("before", cls.before)) if v)
        if order:
            console.print(f"    order: {order}", soft_wrap=True, highlight=False, markup=False)
        for option, type_name, default in describe_options(cls.Options):
            console.print(
                f"    --set {name}.{option}: {type_name} = {default!r}", soft_wrap=True, highlight=False, markup=False
            )


@click.command()
@click.pass_context
def targets(ctx: click.Context) -> None:
    """List the registered backends (compilation targets)."""
    from edgec.pipeline import describe_options

    registry = _registry(ctx)
    table = Table()
    for col in ("name", "package", "pipeline", "options", "description"):
        table.add_column(col)
    for name, cls in sorted(registry.backends.items()):
        options = "\n".join(f"{name}.{n}: {t} = {d!r}" for n, t, d in describe_options(cls.Options)) or "none"
        table.add_row(
            name,
            registry.info[("backend", name)].distribution,
            " > ".join(cls.default_pipeline),
            options,
            cls.description,
        )
    _console().print(table)


@click.command()
def models() -> None:
    """List the bundled models (MODEL = zoo:NAME): inputs, outputs and what each is."""
    try:
        from edgec.zoo.export import zoo_entries
    except ImportError as exc:
        raise OptionError(f"the bundled models need torch: pip install 'edgec[torch]' ({exc})") from None

    table = Table()
    for col in ("model", "inputs", "outputs", "description"):
        table.add_column(col)
    for name, inputs, outputs, description in zoo_entries():
        shapes = "\n".join(f"{k} {list(v)}" for k, v in inputs.items())
        table.add_row(f"zoo:{name}", shapes, ", ".join(outputs), description)
    _console().print(table)
