"""Resources that clean up (python-can's convention): a context manager, close() safe to call
twice, and a ResourceWarning when one is garbage-collected open."""

from __future__ import annotations

import warnings
from typing import Self


class Closeable:
    """Mixin: the subclass sets ``self._closed = False`` when open and implements ``close()``."""

    _closed: bool

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        if getattr(self, "_closed", True):
            return
        warnings.warn(f"{type(self).__name__} was not closed", ResourceWarning, stacklevel=2)
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown: nothing sensible left to do
            pass
