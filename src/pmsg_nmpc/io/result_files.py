"""Result files of a run: timeseries.csv, timeseries.mat, metrics.json and figures.

A result folder is whole or untouched. :func:`write_atomically` (the one writer of
``simulate``, ``compare`` and ``map``) writes every file and a ``manifest.json`` (names,
sizes and SHA-256 of the files, the command, what was run, the package version and a UTC
time) into a fresh hidden sibling of the target, ``.<name>.partial-<pid>-<random>``, and
then puts that folder in the target's place in one step:

- on Linux with an existing target, ``renameat2(RENAME_EXCHANGE)`` swaps the two folders
  atomically and the old one (now under the temporary name) is deleted;
- a target that does not exist yet is a plain rename (atomic);
- elsewhere (or where the file system cannot exchange) an existing target is renamed
  away and the new folder renamed in: two renames, with a moment between them in which
  the target is absent (never partly written).

The new folder replaces the whole target, so no file of an older run is left beside a
newer run's. Only an absent or empty folder, or a result folder of ours (it has our
``manifest.json`` and nothing unlisted beyond it), is replaced; anything else is a
one-line :class:`ParameterError`. SIGINT and SIGTERM during the write (SIGTERM raises
``SystemExit`` while the write lasts) remove the temporary folder and leave the previous
result as it was; the swap itself and the clean-up are not interrupted (a signal arriving
then is delivered right after). A temporary folder left by a killed process (SIGKILL) is
removed by the next write into the same parent once that process is gone (POSIX only:
elsewhere there is no harmless way to ask whether a process still runs).
:func:`verify_result_folder` checks a folder against its manifest.
"""

from __future__ import annotations

import ctypes
import dataclasses
import errno
import functools
import hashlib
import json
import math
import os
import re
import secrets
import shutil
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from types import FrameType
from typing import BinaryIO

import numpy as np

from pmsg_nmpc.errors import ParameterError, WiringError
from pmsg_nmpc.params import MachineParams
from pmsg_nmpc.sim.result import TIMESERIES_COLUMNS as TIMESERIES_COLUMNS  # re-exported
from pmsg_nmpc.sim.result import SimResult, timeseries_columns


def timeseries_table(result: SimResult, machine: MachineParams) -> np.ndarray:
    """``timeseries_columns`` as one array, one column per ``TIMESERIES_COLUMNS`` name."""
    return np.column_stack(list(timeseries_columns(result, machine).values()))


def timeseries_writers(
    result: SimResult,
    machine: MachineParams,
    run: object = None,
    columns: Mapping[str, np.ndarray] | None = None,
) -> dict[str, Callable[[Path], None]]:
    """Writers of timeseries.csv and timeseries.mat.

    The .mat file also carries ``run_json``, what was run (e.g. the scenario) as JSON
    text, so that a MATLAB user has the parameters beside the data (``jsondecode``).
    ``columns`` are ``timeseries_columns(result, machine)`` where the caller has them
    already (the report reads the same: one set of derived columns in memory, not two).
    """
    if columns is None:
        columns = timeseries_columns(result, machine)

    def csv(path: Path) -> None:
        write_csv(path, columns)

    def mat(path: Path) -> None:
        write_mat(path, {**columns, "run_json": json.dumps(plain_json(run))})

    return {"timeseries.csv": csv, "timeseries.mat": mat}


# rows formatted at a time: a buffer of 2.4 MB for 25 columns, which stays in the CPU's
# cache between the formatter and the write (20 000 rows, 12 MB, was slower and larger)
_CSV_CHUNK = 4_000


def write_csv(path: Path, columns: Mapping[str, np.ndarray]) -> None:
    """A CSV file of equal-length columns: the header line, then "%.9g" numbers.

    The text of ``numpy.savetxt(path, table, fmt="%.9g", delimiter=",", header=...,
    comments="")``, which it is where the compiled formatter is missing
    (``pmsg_nmpc.kernels``); in C it takes ≈ 60–80 ns per number instead of ≈ 240 (writing
    included), reading the columns in place a chunk of rows at a time (no table copy).
    """
    import pmsg_nmpc.native.kernels as kernels

    header = ",".join(columns)
    arrays = [np.asarray(c, dtype=float) for c in columns.values()]
    lib = kernels.library()
    if lib is None:
        table = np.column_stack(arrays) if arrays else np.empty((0, 0))
        np.savetxt(path, table, delimiter=",", header=header, comments="", fmt="%.9g")
        return
    rows, cols = (len(arrays[0]) if arrays else 0), len(arrays)
    if any(a.ndim != 1 or len(a) != rows for a in arrays):
        raise ParameterError("write_csv: the columns must be 1-D and of equal length")
    arrays = [a if a.strides[0] % a.itemsize == 0 else np.ascontiguousarray(a) for a in arrays]
    # The columns in place (views into the run's data included): their addresses and
    # strides in doubles.
    ffi = kernels.ffi()
    pointers = ffi.new("double *[]", [kernels.double_pointer(a.ctypes.data) for a in arrays])
    strides = ffi.new("long[]", [a.strides[0] // a.itemsize for a in arrays])
    buffer = np.empty(min(rows, _CSV_CHUNK) * cols * 24 + 1, dtype=np.uint8)
    out = ffi.cast("char *", buffer.ctypes.data)
    with open(path, "wb") as f:
        f.write((header + "\n").encode())
        for start in range(0, rows, _CSV_CHUNK):
            count = min(_CSV_CHUNK, rows - start)
            n = lib.pmsg_format_columns(pointers, strides, cols, start, count, out)
            f.write(buffer.data[:n])


# MAT-file level 5 (MATLAB 5.0 to 7.2 format): data types and array classes used here
_MI_INT8, _MI_INT32, _MI_UINT32, _MI_DOUBLE, _MI_MATRIX, _MI_UTF8 = 1, 5, 6, 9, 14, 16
_MX_CHAR, _MX_DOUBLE = 4, 6


def write_mat(path: Path, variables: Mapping[str, np.ndarray | str]) -> None:
    """A MAT-file (level 5, uncompressed) of 1-D arrays, stored as 1 × N double row
    vectors, and ASCII strings, stored as 1 × L char arrays (``jsondecode`` reads JSON
    text in MATLAB).

    The bytes ``scipy.io.savemat(path, variables, do_compression=False)`` writes, apart
    from the header's creation time (tests/test_sim.py), without importing scipy.io
    (≈ 0.15 s of CPU and 10 MiB per process). Uncompressed: zlib took 2.3 s of a 10 s
    run's 2.5 s of writing (the file is ≈ 3× larger, 8 MB per simulated second).
    """

    def element(data_type: int, data: bytes) -> list[bytes | np.ndarray]:
        # Up to 4 bytes go in the tag's second half ("small data element").
        n = len(data)
        if n <= 4:
            return [np.array([data_type | n << 16], "<u4").tobytes(), bytes(data).ljust(4, b"\0")]
        return [np.array([data_type, n], "<u4").tobytes(), data, b"\0" * (-n % 8)]

    description = f"MATLAB 5.0 MAT-file Platform: {os.name}, Created on: {time.asctime()}"
    buffer = np.empty(_MAT_CHUNK, dtype="<f8")
    with open(path, "wb") as f:
        # 116 bytes of text, 8 of subsystem offset, version 0x0100, "IM": little-endian.
        f.write(description.encode().ljust(116, b"\0") + bytes(8) + b"\x00\x01IM")
        for name, value in variables.items():
            data: list[bytes | np.ndarray]
            if isinstance(value, str):
                text = value.encode("ascii")
                mx_class, length = _MX_CHAR, len(value)
                data = element(_MI_UTF8, text)
            else:
                column = np.asarray(value, dtype="<f8")
                if column.ndim != 1:
                    raise ParameterError(f"write_mat: {name} must be 1-D")
                length, mx_class = len(column), _MX_DOUBLE
                # the column itself, written from where it is (_write_column), 8 bytes a
                # value: never a padding
                tag = np.array([_MI_DOUBLE, column.nbytes], "<u4").tobytes()
                data = [tag, column] if length else element(_MI_DOUBLE, b"")
            parts = [
                *element(_MI_UINT32, np.array([mx_class, 0], "<u4").tobytes()),
                # an empty value is 0 × 0, as savemat writes it
                *element(_MI_INT32, np.array([1, length] if length else [0, 0], "<i4").tobytes()),
                *element(_MI_INT8, name.encode("ascii")),
                *data,
            ]
            size = sum(part.nbytes if isinstance(part, np.ndarray) else len(part) for part in parts)
            if size >= 2**32:
                raise ParameterError(f"write_mat: {name} is too large for a MAT-file level 5")
            f.write(np.array([_MI_MATRIX, size], "<u4").tobytes())
            for part in parts:
                if isinstance(part, np.ndarray):
                    _write_column(f, part, buffer)
                else:
                    f.write(part)


_MAT_CHUNK = 65_536  # values copied at a time from a strided column (a 512 kB buffer)


def _write_column(f: BinaryIO, column: np.ndarray, buffer: np.ndarray) -> None:
    """The column's doubles, in order: directly when contiguous, else through ``buffer``
    a chunk at a time (a column of the run's table is a strided view: no whole copy)."""
    if column.flags.c_contiguous:
        f.write(column.data.cast("B"))
        return
    for start in range(0, len(column), len(buffer)):
        chunk = buffer[: min(len(buffer), len(column) - start)]
        np.copyto(chunk, column[start : start + len(chunk)])
        f.write(chunk.data.cast("B"))


def json_safe(obj: object) -> object:
    """The object with every non-finite float replaced by None (JSON has no NaN)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    return obj


def json_writer(obj: object) -> Callable[[Path], None]:
    """Writer of strict JSON (NaN and infinities as null)."""

    def write(path: Path) -> None:
        path.write_text(json.dumps(json_safe(obj), indent=2, allow_nan=False) + "\n")

    return write


# -- result folders: manifest, target checks, the atomic writer ------------------------

MANIFEST = "manifest.json"
MANIFEST_FORMAT = "pmsg-nmpc result folder"
_TEMPORARY = re.compile(r"^\.(?P<name>.+)\.partial-(?P<pid>\d+)-(?P<token>[0-9a-f]+)$")
# files an operating system or file browser drops into folders on its own
_SYSTEM_FILES = frozenset({".DS_Store", "Thumbs.db", "desktop.ini"})


def plain_json(obj: object) -> object:
    """``obj`` as plain JSON values: a dataclass as the dict of its fields (as
    ``dataclasses.asdict``), tuples as lists, NumPy values as numbers or lists, NaN and
    infinities as None, anything else as its ``repr``. A dataclass inside a list also
    carries its class name under ``"type"`` (a scenario's loads are of several types)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: plain_json(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): plain_json(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        out = []
        for v in obj:
            item = plain_json(v)
            if isinstance(item, dict) and dataclasses.is_dataclass(v):
                item = {"type": type(v).__name__, **item}
            out.append(item)
        return out
    if isinstance(obj, np.ndarray):
        return plain_json(obj.tolist())
    if isinstance(obj, np.generic):
        return plain_json(obj.item())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if obj is None or isinstance(obj, str | int | bool):
        return obj
    if isinstance(obj, Path):
        return str(obj)
    return repr(obj)


def _read_manifest(folder: Path) -> dict | None:
    """The folder's manifest if it is one of ours, else None."""
    try:
        data = json.loads((folder / MANIFEST).read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    if not isinstance(data, dict) or data.get("format") != MANIFEST_FORMAT:
        return None
    if not isinstance(data.get("files"), list):
        return None
    return data


def _listed(manifest: dict) -> set[str]:
    return {f["name"] for f in manifest["files"] if isinstance(f, dict) and "name" in f}


def _target(out_dir: Path) -> Path:
    """The absolute target, symbolic links resolved (the real folder is replaced)."""
    target = Path(os.path.realpath(out_dir))
    if not target.name:
        raise ParameterError(f"--out {out_dir}: is the file-system root; choose a folder")
    return target


def check_target(out_dir: Path) -> Path:
    """ParameterError unless a result folder can be written at ``out_dir``; the target.

    The target must be absent, an empty folder or a result folder of ours (with our
    ``manifest.json`` and no unlisted files), and writable; its parent must be (or be
    creatable in) a writable folder. Nothing is created or changed.
    """
    where = f"--out {out_dir}"
    target = _target(out_dir)
    if os.path.lexists(target):
        if not target.is_dir():
            raise ParameterError(f"{where}: is a file, not a folder; choose another folder")
        try:
            entries = set(os.listdir(target)) - _SYSTEM_FILES
        except OSError as exc:
            raise ParameterError(f"{where}: cannot read the folder ({exc.strerror})") from None
        if entries:
            manifest = _read_manifest(target)
            if manifest is None:
                raise ParameterError(
                    f"{where}: exists and is not a pmsg-nmpc result folder (no {MANIFEST}); "
                    "choose another folder"
                )
            unlisted = sorted(entries - _listed(manifest) - {MANIFEST})
            if unlisted:
                raise ParameterError(
                    f"{where}: holds files of no pmsg-nmpc run ({', '.join(unlisted[:3])}"
                    f"{', ...' if len(unlisted) > 3 else ''}); move them or choose another "
                    "folder"
                )
        if not os.access(target, os.W_OK | os.X_OK):
            raise ParameterError(f"{where}: the folder is not writable; choose another folder")
    ancestor = target.parent
    while not os.path.lexists(ancestor):
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise ParameterError(f"{where}: {ancestor} is a file, not a folder; choose another folder")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise ParameterError(f"{where}: cannot write in {ancestor}; choose another folder")
    return target


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    if os.name != "posix":  # no harmless liveness probe: keep the folder
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # e.g. another user's process
        return True
    return True


def remove_stale_temporaries(parent: Path) -> list[Path]:
    """Remove the temporary folders in ``parent`` left by writers that are gone; the paths.

    Only folders named like ours whose process no longer runs and that hold nothing but
    files are removed.
    """
    removed: list[Path] = []
    try:
        names = os.listdir(parent)
    except OSError:
        return removed
    for name in names:
        match = _TEMPORARY.match(name)
        if match is None or _pid_alive(int(match["pid"])):
            continue
        path = parent / name
        try:
            if path.is_symlink() or not path.is_dir():
                continue
            if any(not entry.is_file(follow_symlinks=False) for entry in os.scandir(path)):
                continue
        except OSError:
            continue
        shutil.rmtree(path, ignore_errors=True)
        removed.append(path)
    return removed


def _temporary_name(target: Path) -> Path:
    return target.parent / f".{target.name}.partial-{os.getpid()}-{secrets.token_hex(4)}"


_AT_FDCWD = -100
_RENAME_EXCHANGE = 2


@functools.cache
def _renameat2() -> Callable[..., int] | None:
    """libc's renameat2 (Linux, glibc 2.28+ / musl 1.2.4+), or None."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (AttributeError, OSError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    fn.restype = ctypes.c_int
    return fn


def _exchange(a: Path, b: Path) -> bool:
    """Swap the folders a and b atomically; False where that is not available."""
    fn = _renameat2()
    if fn is None:
        return False
    if fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False  # kernel or file system without RENAME_EXCHANGE
    raise OSError(err, os.strerror(err), str(b))


def _install(new: Path, target: Path) -> Path | None:
    """Put the folder ``new`` in ``target``'s place; the path now holding the old folder."""
    if os.path.lexists(target):
        if _exchange(new, target):
            return new
        old = _temporary_name(target)
        os.rename(target, old)  # from here to the next rename the target is absent
        try:
            os.rename(new, target)
        except BaseException:
            os.rename(old, target)
            raise
        return old
    os.rename(new, target)
    return None


def fsync_dir(path: Path) -> None:
    """Flush a folder's entries to disk where the system allows it (best effort)."""
    if os.name != "posix":
        return
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _file_entry(path: Path) -> dict:
    """Name, size and SHA-256 of a written file (flushed to disk on the way)."""
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
        os.fsync(fh.fileno())
        size = fh.tell()
    return {"name": path.name, "bytes": size, "sha256": digest.hexdigest()}


class _Entry(threading.Thread):
    """``_file_entry`` of a written file, in a thread while the next file is written
    (hashing, reading and fsync release the GIL: ≈ 0.15 s of a 10 s run's files)."""

    def __init__(self, path: Path) -> None:
        super().__init__(daemon=True)
        self.path = path
        self.entry: dict | None = None
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            self.entry = _file_entry(self.path)
        except BaseException as exc:  # raised in the writing thread by result()
            self.error = exc

    def result(self) -> dict:
        self.join()
        if self.error is not None:
            raise self.error
        assert self.entry is not None
        return self.entry


class _Interrupts:
    """SIGINT/SIGTERM while a result folder is written: raise (so ``finally`` cleans up),
    or, inside :meth:`deferred`, hold the signal until the critical step is done."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.previous: dict[int, object] = {}
        self.deferring = False
        self.pending: int | None = None

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.deferring:
            self.pending = signum
            return
        self.raise_for(signum)

    @staticmethod
    def raise_for(signum: int) -> None:
        if signum == signal.SIGINT:
            raise KeyboardInterrupt
        raise SystemExit(128 + signum)

    def install(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return  # handlers can only be set from the main thread
        for sig in self.SIGNALS:
            old = signal.getsignal(sig)
            if old is signal.SIG_IGN:
                continue  # an ignored signal stays ignored
            self.previous[sig] = old
            signal.signal(sig, self._handle)

    def restore(self) -> None:
        for sig, old in self.previous.items():
            signal.signal(sig, old)  # type: ignore[arg-type]

    def check(self) -> None:
        """Raise for a signal that arrived while deferred."""
        if self.pending is not None:
            signum, self.pending = self.pending, None
            self.raise_for(signum)

    @contextmanager
    def deferred(self) -> Iterator[None]:
        self.deferring = True
        try:
            yield
        finally:
            self.deferring = False


def write_atomically(
    out_dir: Path,
    writers: dict[str, Callable[[Path], None]],
    kind: str = "files",
    run: object = None,
) -> list[Path]:
    """Write a whole result folder at ``out_dir`` or leave it untouched; the files' paths.

    ``writers[name](path)`` writes the file ``name``; ``kind`` is the command ("simulate",
    "compare", "map") and ``run`` what was run, both recorded in ``manifest.json`` (the
    last path returned). ParameterError when ``out_dir`` cannot be (re)placed, see
    :func:`check_target`; a failing writer's error propagates and nothing is changed.
    """
    for name in [*writers, MANIFEST]:
        if not name or name != Path(name).name or name.startswith("."):
            raise ParameterError(f"result file name {name!r}: must be a plain file name")
    if MANIFEST in writers:
        raise ParameterError(f"{MANIFEST} is written by write_atomically itself")
    target = check_target(out_dir)
    parent = target.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ParameterError(f"--out {out_dir}: cannot create {parent} ({exc.strerror})") from None
    guard = _Interrupts()
    guard.install()
    tmp: Path | None = None
    try:
        with guard.deferred():
            remove_stale_temporaries(parent)
            try:
                tmp = _temporary_name(target)
                tmp.mkdir()
            except OSError as exc:
                tmp = None
                raise ParameterError(
                    f"--out {out_dir}: cannot write in {parent} ({exc.strerror})"
                ) from None
        guard.check()
        entries: list[_Entry] = []
        try:
            for name, write in writers.items():
                write(tmp / name)
                if not (tmp / name).is_file():
                    raise WiringError(f"the writer of {name} wrote no file")
                entries.append(_Entry(tmp / name))
                entries[-1].start()
            files = [entry.result() for entry in entries]
        finally:
            for entry in entries:  # none still reads when the folder is removed
                entry.join()
        extra = sorted(set(os.listdir(tmp)) - set(writers))
        if extra:
            raise WiringError(f"writers left unlisted files: {', '.join(extra)}")
        manifest = {
            "format": MANIFEST_FORMAT,
            "kind": kind,
            "version": _package_version(),
            "created_utc": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "run": plain_json(run),
            "files": files,
        }
        json_writer(manifest)(tmp / MANIFEST)
        with (tmp / MANIFEST).open("rb") as fh:
            os.fsync(fh.fileno())
        fsync_dir(tmp)
        with guard.deferred():
            check_target(out_dir)  # the target may have changed while the run ran
            old = _install(tmp, target)
            tmp = old  # the previous result (or None), deleted below
            fsync_dir(parent)
    finally:
        with guard.deferred():
            if tmp is not None:
                shutil.rmtree(tmp, ignore_errors=True)
        guard.restore()
        if guard.pending is not None:  # arrived during the swap or clean-up: deliver it now
            signal.raise_signal(guard.pending)
    return [target / name for name in writers] + [target / MANIFEST]


def _package_version() -> str:
    from pmsg_nmpc import __version__

    return __version__


def verify_result_folder(path: Path) -> list[str]:
    """Problems of the result folder at ``path`` against its manifest; empty when whole."""
    path = Path(path)
    if not path.is_dir():
        return [f"{path}: not a folder"]
    if not (path / MANIFEST).is_file():
        return [f"{path}: no {MANIFEST}"]
    manifest = _read_manifest(path)
    if manifest is None:
        return [f"{path / MANIFEST}: not a pmsg-nmpc manifest"]
    problems = []
    for key in ("kind", "version", "created_utc", "run"):
        if key not in manifest:
            problems.append(f"{MANIFEST}: no {key!r}")
    for entry in manifest["files"]:
        if not isinstance(entry, dict) or not {"name", "bytes", "sha256"} <= set(entry):
            problems.append(f"{MANIFEST}: malformed file entry {entry!r}")
            continue
        file = path / str(entry["name"])
        if not file.is_file():
            problems.append(f"{entry['name']}: missing")
            continue
        size = file.stat().st_size
        if size != entry["bytes"]:
            problems.append(f"{entry['name']}: {size} bytes, manifest says {entry['bytes']}")
            continue
        digest = hashlib.sha256(file.read_bytes()).hexdigest()
        if digest != entry["sha256"]:
            problems.append(f"{entry['name']}: SHA-256 differs from the manifest")
    unlisted = set(os.listdir(path)) - _listed(manifest) - {MANIFEST}
    problems += [f"{name}: not in the manifest" for name in sorted(unlisted)]
    return problems
