"""Never reopen a pseudo-terminal's number after its pty is gone.

A pty (``/dev/pts/N``) lives as long as the program that made it keeps it; once that program
closes it, the kernel gives the number N to the next pty opened on the machine, by any
program, in any network namespace or container sharing /dev/pts. A link that reopens
``/dev/pts/N`` after losing it would then read, and flush, another program's stream (its
reader logs "device reports readiness to read but returned no data (device disconnected or
multiple access on port?)" and loses packets) and the link reads the wrong data.

``PtyGuard`` remembers which pty a port was when it was last opened (the pty slave's inode
times: devpts makes a new inode for every pty) and refuses to open it when the same path
now leads to another pty at the same number while nothing re-made the path: a direct
``/dev/pts/N`` path, or a symlink to it that is still the same symlink (a program that makes
a new pty and re-creates its link, as socat's ``link=`` or the simulated Shimmer3 units, is
followed). Real serial devices (``/dev/ttyUSB0``, ``/dev/rfcomm0``) are not ptys and are
always reopened.
"""
from __future__ import annotations

import os
import stat
from typing import NamedTuple, Optional

PTY_SLAVE_MAJORS = range(136, 144)
"""Unix98 pty slaves' major device numbers (the kernel's devices.txt)."""


class PtyInstance(NamedTuple):
    target: str                      # the pty's path, symlinks resolved
    created_ns: int                  # its inode's ctime: set when devpts made this pty
    link: Optional[tuple[int, int]]  # the symlink given (inode, ctime), None for a direct path


def pty_instance(path: str) -> Optional[PtyInstance]:
    """Which pty ``path`` leads to now; None when it is not a pty (or does not exist)."""
    try:
        first = os.lstat(path)
        target = os.path.realpath(path)
        st = os.stat(target)
    except OSError:
        return None
    if not stat.S_ISCHR(st.st_mode) or os.major(st.st_rdev) not in PTY_SLAVE_MAJORS:
        return None
    link = (first.st_ino, first.st_ctime_ns) if stat.S_ISLNK(first.st_mode) else None
    return PtyInstance(target, st.st_ctime_ns, link)


class PtyGuard:
    """``refusal()`` before each open, ``opened()`` after each successful one."""

    def __init__(self, path: str):
        self.path = path
        self.known: Optional[PtyInstance] = None

    def refusal(self) -> Optional[str]:
        """Why ``path`` must not be opened now, or None."""
        now = pty_instance(self.path)
        was = self.known
        if was is None or now is None or now.target != was.target or now.link != was.link:
            return None
        if now.created_ns == was.created_ns:
            return None
        return (f'{self.path} now leads to another pseudo-terminal at {now.target}: the one it was '
                'is closed (its program ended) and the kernel gave its number to a new pty, '
                "someone else's; not opened (retrying until the path is re-made or that pty ends)")

    def opened(self) -> None:
        self.known = pty_instance(self.path)
