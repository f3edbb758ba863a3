"""Errors that reach the user. Each names what was being read: file, topic and message index."""

from __future__ import annotations

from pathlib import Path


class SlamPrError(Exception):
    """Base class for errors that the CLI reports as one clear line, with a non-zero exit."""


class InputError(SlamPrError):
    """Bad input data: a corrupt bag, a malformed message, an unreadable file.

    The message reads ``<file>: topic <topic>, message <index>: <reason>`` with the parts
    that are known, so a user can find the offending message. ``index`` counts the topic's
    messages across all files read together (split bags); ``file_index``, where it differs, is
    the message's index within ``file`` and is shown too.
    """

    def __init__(
        self,
        reason: str,
        *,
        file: str | Path | None = None,
        topic: str | None = None,
        index: int | None = None,
        file_index: int | None = None,
    ) -> None:
        self.reason = reason
        self.file = None if file is None else str(file)
        self.topic = topic
        self.index = index
        self.file_index = file_index
        super().__init__(self._format())

    def _format(self) -> str:
        where = []
        if self.topic is not None:
            where.append(f"topic {self.topic}")
        if self.index is not None:
            within = f" ({self.file_index} in this file)" if self.file_index not in (None, self.index) else ""
            where.append(f"message {self.index}{within}")
        head = self.file or ""
        if where:
            head = f"{head}: {', '.join(where)}" if head else ", ".join(where)
        return f"{head}: {self.reason}" if head else self.reason


class ConfigError(SlamPrError):
    """An invalid setting or combination of settings."""
