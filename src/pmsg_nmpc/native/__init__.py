"""The native (C) side of the package that needs only the standard library.

``build``: the system C compiler, the cache folder of the compiled libraries and its
build lock; ``kernels``: the compiled per-sample steps; ``unidiff``: the applier of the
NMPC solver's patch. Nothing here imports a third-party library, so a process that only
loads compiled code (a warm cache) pays for none.
"""

from __future__ import annotations

from pmsg_nmpc.native.build import (
    build_lock,
    build_once,
    cache_dir,
    child_setup,
    compiler_version,
    find_compiler,
)

__all__ = [
    "build_lock",
    "build_once",
    "cache_dir",
    "child_setup",
    "compiler_version",
    "find_compiler",
]
