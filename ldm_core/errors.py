"""The one error model: an exception's class says whether running the same work again can succeed.

    LDMError            the base of the project's own errors
    ├─ PermanentError   running again with the same arguments gives the same error (an invalid spec, an env the
    │                   library lacks, a candidate that cannot act in the env, a dataset that does not verify):
    │                   a unit is not retried, its owner fails with the reason; a process exits EXIT_PERMANENT (2)
    └─ TemporaryError   may pass when run again (a store or an env server that went away, a lost lease): a unit
                        is retried within its owner's retry budget; a process exits EXIT_TEMPORARY (1)

As Kopf's `PermanentError` / `TemporaryError` and Gymnasium's `error.py`: each module's error class derives from
one of the two (and from the builtin it always was, `ValueError`, `RuntimeError`, …, so existing `except`s hold),
and nothing decides a retry from a class name or a message. An error of no class here (a bug, a `MemoryError`) is
temporary: retrying costs a little, failing a sweep for good on a passing fault costs the sweep.

A permanent error raised `from` a temporary one (a dataset that could not be read because the store was gone) is
temporary: its cause decides. Pydantic's `ValidationError` (a document that does not validate) is permanent.
The env server (Python 3.8, stdlib + numpy) does not import this module; the env client maps the error replies
it sends to these classes, once (`ldm_core.envs.client.remote_error`).

This module imports only pydantic's core: the operator, the CLI and every worker import it.
"""

from __future__ import annotations

from pydantic_core import ValidationError

EXIT_TEMPORARY = 1
EXIT_PERMANENT = 2


class LDMError(Exception):
    """The base of the project's errors; the message names the object and field it is about."""


class PermanentError(LDMError):
    """Running again with the same arguments gives the same error: not retried (exit status 2)."""


class TemporaryError(LDMError):
    """May pass when run again: retried within the owner's retry budget (exit status 1)."""


# Errors of other libraries that are permanent by their nature.
FOREIGN_PERMANENT: tuple[type[BaseException], ...] = (ValidationError,)


def is_permanent(exc: BaseException) -> bool:
    """Whether running again with the same arguments gives the same error (see the module docstring)."""
    if isinstance(exc.__cause__, TemporaryError):
        return False
    return isinstance(exc, (PermanentError, *FOREIGN_PERMANENT))


def exit_code(exc: BaseException) -> int:
    """The exit status of a process that ends on `exc`: EXIT_PERMANENT when not worth a retry, else EXIT_TEMPORARY."""
    return EXIT_PERMANENT if is_permanent(exc) else EXIT_TEMPORARY
