"""The C toolchain of the compiled code: the compiler, the cache folder and its lock.

The NMPC solvers (``control.nmpc.codegen``) and the simulation kernels (``kernels``) are
compiled with the system C compiler (``$CC``, else ``cc``, else ``gcc``) into one cache
folder: ``$PMSG_NMPC_CACHE``, else ``$XDG_CACHE_HOME/pmsg-nmpc``, else
``~/.cache/pmsg-nmpc``. The design cache (``disk_cache``) keeps its results there too.
A build holds the folder's lock (``fcntl.flock`` on ``.build.lock``), so processes that
build the same library at once build it once, and a temporary build folder seen while
holding the lock belongs to a build that was killed.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import os
import shutil
import signal
import subprocess
import sys
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

if sys.platform != "win32":
    import fcntl

_LOCK_NAME = ".build.lock"


def find_compiler() -> str | None:
    """Path of the system C compiler ($CC, cc or gcc), or None."""
    for name in (os.environ.get("CC"), "cc", "gcc"):
        if name:
            path = shutil.which(name)
            if path:
                return path
    return None


@functools.cache  # ≈ 2 ms a call; the installed compiler does not change in a process
def compiler_version(compiler: str) -> str:
    """What ``compiler --version`` prints (empty if it prints nothing or fails): part of
    the key of a compiled library, so that another compiler at the same path builds anew."""
    try:
        proc = subprocess.run(
            [compiler, "--version"], capture_output=True, text=True, check=False, timeout=30
        )
    except (OSError, subprocess.SubprocessError):
        return ""
    return proc.stdout.strip()


def cache_dir() -> Path:
    """Folder of the compiled libraries and the cached designs (see the module docstring
    for the order)."""
    env = os.environ.get("PMSG_NMPC_CACHE")
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg).expanduser() if xdg else Path.home() / ".cache"
    return base / "pmsg-nmpc"


@contextlib.contextmanager
def build_lock(directory: Path) -> Iterator[None]:
    """Exclusive lock of the cache folder between processes (and threads): one build
    at a time (the NMPC solvers' and the simulation kernels'), so a temporary build
    folder seen while holding it is a stale one."""
    fd = os.open(directory / _LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        if sys.platform != "win32":
            fcntl.flock(fd, fcntl.LOCK_EX)  # released when fd is closed
        yield
    finally:
        os.close(fd)


def build_once(target: Path, build: Callable[[Path], Path]) -> Path:
    """``target`` (a file of the cache folder), made by ``build(tmp)`` if it is not there
    yet: ``build`` writes into the empty temporary folder ``tmp`` and returns the file it
    made. The build holds the folder's lock (processes that need the same file build it
    once) and the file is moved into place whole (readers see none or a whole one).
    Exceptions of ``build`` propagate, and nothing is left behind."""
    if target.exists():
        return target
    directory = target.parent
    directory.mkdir(parents=True, exist_ok=True)
    with build_lock(directory):
        if target.exists():  # built by another process while this one waited
            return target
        tmp = Path(tempfile.mkdtemp(prefix=f".{target.stem}-", dir=directory))
        try:
            os.replace(build(tmp), target)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return target


def child_setup() -> Callable[[], None] | None:
    """The ``preexec_fn`` of a compiler child on Linux: it gets SIGKILL when its parent
    dies, so a killed build does not leave a compiler running. None elsewhere."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    prctl.argtypes = [ctypes.c_int, ctypes.c_ulong]
    prctl.restype = ctypes.c_int
    return functools.partial(_die_with_parent, prctl, int(signal.SIGKILL), os.getpid())


def _die_with_parent(prctl: Callable[[int, int], int], sig: int, parent: int) -> None:
    # Runs in the child between fork and exec: nothing but the two system calls.
    prctl(_PR_SET_PDEATHSIG, sig)
    if os.getppid() != parent:  # the parent died before the prctl
        os._exit(1)


_PR_SET_PDEATHSIG = 1
