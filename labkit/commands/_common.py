"""What every command shares: the consoles, the progress bar, tables and JSON printing.

Tables: `new_table` makes every column but the free-text ones (`fold`: file names, paths, notes)
a column that is never wrapped or cut (ids, names, numbers, states), and `print_table` prints it
so that those columns stay whole at any width (piped output defaults to 80 columns): the
free-text columns are folded onto more lines instead, and a table whose whole columns alone are
wider than the console is printed wider than the console rather than cut.
"""

from __future__ import annotations

import click
from rich import box
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table
from rich.text import Text

from .. import jsonutil

console = Console()
err_console = Console(stderr=True)


def progress_bar() -> Progress:
    """The progress bar every long command uses (on stderr, so that --json output stays clean)."""
    return Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeRemainingColumn(), console=err_console, transient=False)


def report_interrupted(kept: dict[str, dict], again: str) -> None:
    """After Ctrl-C in a reconstruction: say on stderr what each touched run holds and how to go
    on (`again`: the command that resumes it); the caller then re-raises (labkit exits 130)."""
    for name, d in kept.items():
        err_console.print(plain(f"interrupted: {name}: {d.get('frames', 0)} frame(s) stored in {d.get('run')}, "
                                f"{d.get('frames_missing', '?')} of {d.get('frames_expected', '?')} requested still "
                                "missing"), highlight=False, soft_wrap=True)
    err_console.print(plain(f"nothing stored is lost; to continue: {again}"), highlight=False, soft_wrap=True)


FOLD_MIN = 8  # narrowest a folded column is made (characters)


def new_table(title: str, columns, fold=(), words=(), **kwargs) -> Table:
    """A rich Table with `columns` (header names, or (name, {add_column keyword arguments})), laid
    out by `print_table`: columns in `fold` (free text: file names, paths, notes) may be folded
    anywhere, columns in `words` (lists of ids, messages) wrap between words only, and all others
    (ids, names, numbers, states) are kept whole on one line. Headers may wrap between words."""
    t = LaidOutTable(title=title, **kwargs)
    for col in columns:
        name, opts = (col, {}) if isinstance(col, str) else col
        t.add_column(name, overflow="fold", **opts)
        t.layouts.append("fold" if name in fold else "words" if name in words else "whole")
    return t


class LaidOutTable(Table):
    """A rich Table that knows how each column may be laid out (`layouts`: "whole", "words" or
    "fold" per column, see `new_table`); a column it does not know folds."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.layouts: list[str] = []


def _cell_width(cell, words: bool = False) -> int:
    """Widest line (or with `words`, widest word) of a cell, a markup string or a rich Text, in
    terminal cells; 1 for other renderables."""
    if isinstance(cell, str):
        text = Text.from_markup(cell)
    elif isinstance(cell, Text):
        text = cell
    else:
        return 1
    parts = text.plain.split() if words else text.plain.split("\n")
    return max((Text(x).cell_len for x in parts), default=0)


def _padding(t: Table, i: int) -> int:
    """Horizontal padding (characters) of column `i` as rich lays it out (collapsed padding keeps
    the right side only; without pad_edge the outer sides are 0)."""
    _, right, _, left = t.padding
    if t.collapse_padding:
        left = 0
    if not t.pad_edge:
        left = 0 if i == 0 else left
        right = 0 if i == len(t.columns) - 1 else right
    return left + right


def layout_table(t: Table, width: int) -> int:
    """Fix the width of every column of `t` (made by `new_table`, rows added) for a console
    `width` characters wide: whole columns get at least their widest cell, the others at least
    their widest word (`words`) or min(widest cell, FOLD_MIN) (`fold`), and what is left of
    `width` is shared out up to each column's widest cell and header (a header wraps only where
    nothing is left). Returns the table's total width, more than
    `width` when the whole columns and the minimums alone do not fit."""
    n = len(t.columns)
    overhead = (2 if t.box and t.show_edge else 0) + (max(n - 1, 0) if t.box else 0) + \
        sum(_padding(t, i) for i in range(n))
    lo, hi = [], []
    kinds = list(getattr(t, "layouts", []))
    for i, col in enumerate(t.columns):
        kind = kinds[i] if i < len(kinds) else "fold"
        head_word = _cell_width(col.header, words=True) if t.show_header else 0
        natural = max([_cell_width(col.header) if t.show_header else 0, *map(_cell_width, col.cells)], default=1)
        body = max(map(_cell_width, col.cells), default=0)
        if kind == "whole":
            low = max(body, head_word, 1)
        elif kind == "words":
            low = max([head_word, *(_cell_width(c, words=True) for c in col.cells)], default=1)
        else:
            low = max(min(natural, FOLD_MIN), 1)
        lo.append(low)
        hi.append(max(natural, low))
    widths = list(lo)
    spare = width - overhead - sum(widths)
    while spare > 0:  # one character at a time to the column furthest from its widest cell
        gap, i = max((h - w, i) for i, (w, h) in enumerate(zip(widths, hi)))
        if gap <= 0:
            break
        widths[i] += 1
        spare -= 1
    for col, w in zip(t.columns, widths):
        col.width, col.min_width, col.no_wrap = w, None, False
    return overhead + sum(widths)


def print_table(t: Table, out: Console | None = None) -> None:
    """Print `t` (from `new_table`) on `out` (default: the stdout console) with its whole columns
    never folded or cut (see `layout_table`): bordered at the console's width when it fits, else
    without borders, else (whole columns wider than the console) at the width it needs."""
    out = out or console
    if layout_table(t, out.width) > out.width:  # compact: a rule under the header, two spaces between cells
        t.box, t.show_edge, t.collapse_padding, t.pad_edge = box.SIMPLE_HEAD, False, True, False
    need = layout_table(t, out.width)
    if need <= out.width:
        out.print(t)
        return
    wide = Console(file=out.file, width=need, color_system=out.color_system, force_terminal=out.is_terminal,
                   no_color=out.no_color, highlight=False)
    wide.print(t)


def fmt(value, spec: str = ".4f", scale: float = 1.0, unit: str = "", missing: str = "n/a") -> str:
    """`value * scale` formatted with `spec` and `unit`, or `missing` when it is None or not finite."""
    import math

    if value is None or not isinstance(value, (int, float)) or not math.isfinite(value):
        return missing
    return f"{value * scale:{spec}}{unit}"


def print_json(obj) -> None:
    """Print `obj` as indented, strict JSON on stdout (NaN/inf as null, numpy as numbers; see labkit.jsonutil)."""
    click.echo(jsonutil.dumps(obj, indent=2))



# C0 controls except tab and newline, DEL and C1 controls: shown as \xNN, never sent to the terminal
_CONTROL = {c: f"\\x{c:02x}" for c in [*range(0x00, 0x09), *range(0x0b, 0x20), *range(0x7f, 0xa0)]}


def plain(value) -> str:
    """`value` as text that is safe to print through rich: control characters (ESC, ...) shown as
    \\xNN and square brackets escaped, so that user-supplied text (file names, header fields,
    substrate names, protocol prompts, error messages) is printed as it is and never read as markup."""
    return escape(str(value).translate(_CONTROL))
