"""Rich progress bars for long work, with the rate in the unit a user thinks in (scans/s)."""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator


@contextlib.contextmanager
def progress_bar(description: str, unit: str = "scans", *, enabled: bool = True) -> Iterator[Callable[..., None]]:
    """Yield ``update(done, total, info="", stage=None)``; draws a bar on stderr, from the first
    update on, with ``unit``/s, elapsed, ETA and ``info`` (e.g. loops accepted so far).
    ``stage``: a later stage of the work (``"refine"``), drawn as a bar of its own below the first."""
    if not enabled:
        yield lambda done, total, info="", stage=None: None
        return
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    columns = (
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[rate]}"),
        TimeElapsedColumn(),
        TextColumn("ETA"),
        TimeRemainingColumn(),
        TextColumn("{task.fields[info]}"),
    )
    # The bar is drawn from the first update on, so an input refused before any work starts
    # (a missing file, a topic not in the bag) prints its error without an empty bar above it.
    bar = Progress(*columns, console=Console(stderr=True), transient=False)
    tasks: dict[str, int] = {}

    def update(done: int, total: int, info: str = "", stage: str | None = None) -> None:
        name = stage or description
        if not tasks:
            bar.start()
        if name not in tasks:  # a later stage of the same work gets a bar of its own
            tasks[name] = bar.add_task(name, total=None, rate="", info="")
        task = tasks[name]
        elapsed = next(t for t in bar.tasks if t.id == task).elapsed or 0.0
        rate = f"{done / elapsed:.1f} {unit}/s" if elapsed > 0 else ""
        bar.update(task, completed=done, total=total, rate=rate, info=info)

    try:
        yield update
    finally:
        if tasks:
            bar.stop()
