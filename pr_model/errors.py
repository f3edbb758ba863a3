"""Errors raised by pr_model for bad input data, and the one line a CLI prints for one."""

from __future__ import annotations


class PRModelError(Exception):
    """Base class for pr_model errors that a CLI reports as one clear line."""


class DatasetError(PRModelError):
    """A dataset file is missing, malformed, or refused (for example an unsafe pickle)."""


def print_error(e: BaseException) -> None:
    """``error: <message>`` in red on stderr, for both CLIs: one line however long its paths (no
    wrapping), the message's own brackets printed as they are (no markup), an OSError as
    ``<file>: <reason>``."""
    from rich.console import Console
    from rich.markup import escape

    message = str(e) if not isinstance(e, OSError) or not e.filename else f"{e.filename}: {e.strerror}"
    Console(stderr=True).print(f"[bold red]error:[/] {escape(message)}", highlight=False, markup=True, soft_wrap=True)
