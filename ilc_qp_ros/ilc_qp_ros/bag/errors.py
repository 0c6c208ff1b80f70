"""The errors of the bag package."""

from __future__ import annotations

__all__ = ["BagError", "DefinitionNotFoundError"]


class BagError(ValueError):
    """Bad input to the bag writer or reader: the text says which value and why."""


class DefinitionNotFoundError(BagError, LookupError):
    """No usable message definition for a type: not in the typestore, not installed."""
