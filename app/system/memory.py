"""Memory that a long-running process gives back.

glibc's ``malloc`` serves a block of 128 KB or more with its own ``mmap`` (returned to
the system by ``free``), but it raises that threshold to the size of every such block
freed, up to 32 MB: after the first freed request body of 1.4 MB, later ones come
from the heap's arenas (one per thread that allocates), which keep the freed memory.
Under a client that sends large bodies in parallel, the robot API's process grew by
about 190 MB that way in its first minute (``omnisurface soak``, 0.5 scale, the hostile
mix: 352 -> 545 MB resident, flat afterwards); with the threshold fixed at 256 KB it
grew by 16 MB.

:func:`give_back_large_blocks` fixes the threshold (``mallopt(M_MMAP_THRESHOLD)``, which
also turns the dynamic adjustment off). Linux with glibc only; elsewhere it does nothing
and returns False.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

#: blocks of this size and larger get their own mapping, given back when freed
MMAP_THRESHOLD = 256 * 1024
_M_MMAP_THRESHOLD = -3
_done = False


def give_back_large_blocks(threshold: int = MMAP_THRESHOLD) -> bool:
    """Serve blocks of ``threshold`` bytes or more with their own mapping from now on
    (this process). True where it took effect (glibc), False elsewhere."""
    global _done
    if _done:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):   # not glibc (musl has no mallopt to speak of)
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    _done = bool(mallopt(_M_MMAP_THRESHOLD, int(threshold)))
    return _done
