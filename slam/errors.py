"""Errors of the slam layer (readers, sync, assembly, ct-SLAM)."""

from robots.errors import CtbenchError


class InputError(CtbenchError):
    """A file, topic or message cannot be used; the message names which and why."""


class SyncError(CtbenchError):
    """The time synchronisation could not be established."""


class SlamError(CtbenchError):
    """Parameters or data that the continuous-time SLAM cannot work with."""


def validation_issue(e) -> tuple[str, str, str]:
    """The first problem of a pydantic ``ValidationError``: (dotted key, message, error type).

    The key is "" for a model-level check; the message drops pydantic's "Value error, " prefix,
    since a model check's own message already says what is wrong.
    """
    first = e.errors()[0]
    loc = ".".join(str(x) for x in first["loc"])
    return loc, first["msg"].removeprefix("Value error, "), first["type"]


def validation_message(e) -> str:
    """One line for a pydantic ``ValidationError``: the dotted key and what is wrong."""
    loc, msg, _ = validation_issue(e)
    return f"{loc}: {msg}" if loc else msg
