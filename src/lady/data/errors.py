"""Errors raised while reading a cache. Each names the file, the token and what was expected.

Every class derives from :class:`CacheError`, so a caller that skips bad samples catches one type.
"""

from __future__ import annotations

import os


class CacheError(Exception):
    """A problem with a cache file or its index; ``path`` and ``token`` say where."""

    def __init__(self, message: str, *, path: str | os.PathLike | None = None, token: str | None = None):
        self.path = None if path is None else str(path)
        self.token = token
        where = []
        if self.path is not None:
            where.append(f"file {self.path}")
        if token is not None:
            where.append(f"token {token}")
        prefix = f"[{', '.join(where)}] " if where else ""
        super().__init__(prefix + message)
        self.reason = message


class UnsafePickleError(CacheError):
    """A pickle asked for a global outside the admitted set; nothing in it was executed."""


class CorruptFileError(CacheError):
    """A truncated or otherwise unreadable ``.gz`` / pickle / JSON file."""


class MissingBuilderError(CacheError):
    """A token directory lacks a builder file (e.g. ``transfuser_target.gz``)."""


class SchemaMismatchError(CacheError):
    """A builder dict has a missing key, or a tensor with the wrong shape or dtype."""


class NonFiniteError(CacheError):
    """A tensor holds NaN or inf."""


class IndexMissingError(CacheError):
    """The cache root has no ``index.json`` (or ``meta.json``)."""


class IndexInvalidError(CacheError):
    """``index.json`` or ``meta.json`` is malformed, or names tokens that are not in the cache."""


class ProfileMismatchError(CacheError):
    """The cache's resolution profile is not the one the model was configured for."""


class CacheTooLargeError(CacheError):
    """A cache file (or what it decompresses to, or an object its pickle builds) is over the read limits
    (:class:`lady.data.unpickle.ReadLimits`)."""


class UnsafePathError(CacheError):
    """A token or log name in ``index.json`` would read a file outside the cache root."""


class OutOfRangeError(CacheError):
    """A tensor's values load but are wrong: a class id outside its classes, a magnitude or step length
    no vehicle reaches, or a value that overflows the batch dtype."""
