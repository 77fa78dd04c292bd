"""The error every layer raises for a bad config, below all of them.

``ConfigError`` is raised where a config is read (``parrender.config``) and where it is used: the
plan compiler (``decomp.compound``), the engines (``parallel``). It lives here, under every layer,
so that raising it imports nothing above the raiser; ``parrender.config`` re-exports it.
"""

from __future__ import annotations

MAX_MESSAGE_CHARS = 400
"""Longest ``ConfigError`` message: a longer one keeps its start and end and cuts the middle."""


class ConfigError(ValueError):
    """A config file is malformed; the message names the file and the key path."""

    def __init__(self, message: str = ""):
        message = str(message)
        if len(message) > MAX_MESSAGE_CHARS:
            # a hostile file can make a value or a key path huge: keep the start (file, key) and the
            # end (what is wrong), cut the middle
            half = MAX_MESSAGE_CHARS // 2
            message = f"{message[:half]} ...[{len(message) - 2 * half:,} characters cut]... {message[-half:]}"
        super().__init__(message)
