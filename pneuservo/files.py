"""Reading a file a user named, from a process that must not wait on it.

Only a regular file is read, of at most a given size, as UTF-8. It is checked before it is
opened (opening a device can act on it), opened O_NONBLOCK (a FIFO swapped in since never
blocks the open) and checked again on the open descriptor: the daemon's service, one thread,
never waits on a writer that never comes (a FIFO given as a config file hung every client,
`ctl disable` included). The trajectory's profile files and the config files both read so.
"""

from __future__ import annotations

import os
import stat

_KINDS = ((stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
          (stat.S_ISDIR, "a directory"), (stat.S_ISSOCK, "a socket"))


class FileRefused(ValueError):
    """Why a file was not read, without its path (the caller names it)."""


def read_regular(path: str | os.PathLike, limit: int) -> str:
    """The text of a regular file of at most ``limit`` bytes; FileRefused for anything else."""
    try:
        st = os.stat(path)
        if stat.S_ISREG(st.st_mode):
            fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC)
            try:
                st = os.fstat(fd)
                if stat.S_ISREG(st.st_mode) and st.st_size <= limit:
                    data = os.read(fd, limit + 1)
                    if len(data) > limit:
                        st = os.fstat(fd)  # it grew while we read
            finally:
                os.close(fd)
    except OSError as exc:
        raise FileRefused(exc.strerror or str(exc)) from None
    if not stat.S_ISREG(st.st_mode):
        kind = next((name for test, name in _KINDS if test(st.st_mode)), "not a regular file")
        raise FileRefused(f"it is {kind}: only a regular file is read")
    if st.st_size > limit or len(data) > limit:
        raise FileRefused(f"larger than {limit} bytes")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        raise FileRefused("not UTF-8 text") from None
