"""`--help` that reads at 80 columns: descriptions get the room, flags look like flags.

typer's rich help (0.29) lays the options out in six columns (name, short name, negative name,
negative short name, type with its range, description) and lets rich shrink the widest columns first,
so at 80 columns every description was squeezed to ~20 characters and long defaults were cut; it also
printed `<bool>` beside every flag, which suggested `--no-critic true` (an error). `install()` replaces
that one panel with three columns (a `*` for required, the names with their type, the description
taking the rest of the width, a number range after the default) and drops the type of flags. Everything
else is typer's own rendering: the usage line, the panels, the styles and the highlighters.

`reflow()` joins the hard-wrapped lines of a command's docstring: typer keeps single line breaks in
rich markup mode, so a docstring wrapped at 110 characters printed as lines broken in the middle at 80.
Lines that start an example (`Example:`, `Then:`, ...) or are indented keep their own line.
"""

from __future__ import annotations

import inspect
import re

# A line that starts with one of these keeps its own line in the help text.
_OWN_LINE = re.compile(r"^(\s|Examples?:|Then:|Robot side|`--list` ends)")


def reflow(doc: str | None) -> str | None:
    """Join the single line breaks of each paragraph, except before example lines and indented lines."""
    if not doc:
        return doc
    paragraphs = []
    for paragraph in inspect.cleandoc(doc).split("\n\n"):
        lines: list[str] = []
        for line in paragraph.split("\n"):
            if lines and not _OWN_LINE.match(line) and not _OWN_LINE.match(lines[-1]):
                lines[-1] = f"{lines[-1]} {line.strip()}"
            else:
                lines.append(line)
        lines = [re.sub(r"(\S)   +", r"\1  ", line) for line in lines]  # alignment padding of example comments
        paragraphs.append("\n".join(lines))
    return "\n\n".join(paragraphs)


def reflow_app(app) -> None:
    """`reflow` the help of every command of a typer app and of its sub-apps (in place, before it runs)."""
    for info in app.registered_commands:
        if info.help is None and info.callback is not None:
            info.help = reflow(info.callback.__doc__)
        elif info.help:
            info.help = reflow(info.help)
    for group in app.registered_groups:
        reflow_app(group.typer_instance)


def _type_label(param, ctx) -> str:
    """`<int>` for an int with a range (the range goes after the description), "" for a flag."""
    from typer.core import TyperOption

    if isinstance(param, TyperOption) and (param.is_flag or param.count):
        return ""
    label = param.display_type_rich(ctx=ctx) or ""
    return label.replace(" range>", ">")


def _print_options_panel(*, name, params, ctx, markup_mode, console) -> None:
    from rich.panel import Panel
    from rich.table import Table
    from rich.text import Text
    from typer import rich_utils as ru
    from typer.core import TyperArgument

    if not params:
        return
    required_column = any(p.required for p in params)
    table = Table(show_header=False, expand=True, box=None, pad_edge=False, padding=(0, 1), highlight=True)
    if required_column:
        table.add_column(no_wrap=True)
    table.add_column(no_wrap=True)
    table.add_column(ratio=1)
    for param in params:
        if isinstance(param, TyperArgument):
            names = Text(param._rich_display_name())
        else:
            names = ru.highlighter(Text(", ".join(param.opts)))
            if param.secondary_opts:
                names.append("\n")
                names.append_text(ru.negative_highlighter(Text(", ".join(param.secondary_opts))))
        label = _type_label(param, ctx)
        if label:
            names.append(" ")
            names.append_text(ru.types_highlighter(Text(label, style=ru.STYLE_TYPES)))
        description = ru._get_parameter_help(param=param, ctx=ctx, markup_mode=markup_mode)
        span = param._get_number_range_help_str() if hasattr(param, "_get_number_range_help_str") else None
        if span:
            description.renderables.append(Text(f"[{span}]", style=ru.STYLE_OPTION_DEFAULT))
        row = [names, description]
        if required_column:
            row.insert(0, Text(ru.REQUIRED_SHORT_STRING, style=ru.STYLE_REQUIRED_SHORT) if param.required else "")
        table.add_row(*row)
    console.print(Panel(table, border_style=ru.STYLE_OPTIONS_PANEL_BORDER, title=name, title_align=ru.ALIGN_OPTIONS_PANEL))


def install(app) -> None:
    """Reflow the app's docstrings and use the three-column options panel for every command's help."""
    from typer import rich_utils

    reflow_app(app)
    rich_utils._print_options_panel = _print_options_panel
