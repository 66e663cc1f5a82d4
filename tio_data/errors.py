"""User-facing errors. The CLI turns exactly these into one line and exit code 2;
anything else is a bug and keeps its traceback."""

from __future__ import annotations


class TioDataError(Exception):
    """Base of every error a user can cause and fix (bad recipe, missing folder, ...)."""


class UnknownNameError(TioDataError, KeyError):
    """An adapter or task name that is not registered; the message lists the known ones."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


class InputDriftError(TioDataError):
    """A file most of whose records fail the same structural check: a schema drift or an
    adapter bug, which must not pass for bad data. The message names the file and examples."""


class UnknownEvaluationImageError(TioDataError):
    """A rejected evaluation record whose image cannot be known, so that its image cannot
    be kept out of training, while the recipe says ``unknown_evaluation_images: error``
    (the default). The message names the file and the record."""
