"""Leaf errors: importing this costs nothing (no numpy, no pydantic), so the CLI can catch them
before it knows which command runs."""

from __future__ import annotations


class ConfigError(Exception):
    """A config, scenario or argument that failed validation. ``errors`` is a list of messages."""

    def __init__(self, errors: list[str]) -> None:
        super().__init__("\n".join(errors))
        self.errors = errors
