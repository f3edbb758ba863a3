"""Errors raised by pr_model for bad input data."""

from __future__ import annotations


class PRModelError(Exception):
    """Base class for pr_model errors that a CLI reports as one clear line."""


class DatasetError(PRModelError):
    """A dataset file is missing, malformed, or refused (for example an unsafe pickle)."""
