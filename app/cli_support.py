"""What every `humanlike` subcommand shares, in a module of its own so that the command modules
of each capability (e.g. `app.play.commands`) and `app.cli`, which includes them, import it
without importing each other."""

from __future__ import annotations


class CommandError(RuntimeError):
    """A command cannot do what was asked; the message says why (exit status 1)."""
