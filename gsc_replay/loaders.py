"""One guarded loader for every input that is not a log: JSON, TOML and ``.npz`` files, and the check before them.

A config (``--config``), a results store, a manifest, a sensor profile, a stage file, a checkpoint's sidecar or a
trace may be damaged or hostile: a FIFO or a device (a reader would block or read forever), a huge file, bytes
that are not UTF-8, nesting thousands of levels deep (``RecursionError``), an integer of thousands of digits
(``ValueError``), an array header that declares more bytes than the file holds (``MemoryError``). Each is
refused here in one line naming the file, before it costs time or memory, as the caller's own error class (a
:class:`~gsc_replay.errors.GscError`; :class:`~gsc_replay.errors.InputFileError` by default). Logs have their
own reader (:mod:`gsc_replay.logs`). The writing side of JSON is here too: :func:`json_text` writes standard JSON
(a NaN or an infinity as ``null``), which any strict reader takes.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import stat
import sys
import tomllib
import zipfile
import zlib
from collections.abc import Iterator
from typing import IO, Any

import numpy as np

from gsc_replay.errors import GscError, InputFileError
from gsc_replay.fsutil import file_kind

MAX_TEXT_BYTES = 64 << 20
"""The largest JSON or TOML file read (the largest results store, of a 3-task 20-seed sweep, is about 3 MB)."""
MAX_DEPTH = 64
"""The deepest nesting of objects and lists read (a results store nests 9 deep)."""
MAX_NPZ_BYTES = 1 << 30
"""The most bytes the arrays of one ``.npz`` may hold, uncompressed (a trace of a whole episode is a few MB)."""
MAX_INT_DIGITS = 4300
"""Python's limit on the digits of an integer read from text (``sys.get_int_max_str_digits``'s default)."""

ErrorType = type[GscError]


def _size(n: int) -> str:
    for unit, shift in (("GiB", 30), ("MiB", 20), ("kiB", 10)):
        if n >= 1 << shift:
            return f"{n / (1 << shift):.4g} {unit}"
    return f"{n} bytes"


def check_regular_file(path: str | os.PathLike, what: str, error: ErrorType = InputFileError,
                       where: str | None = None) -> os.stat_result:
    """``os.stat`` (which opens nothing) and refuse anything but a regular file (a symlink to one is followed).

    Args:
        path: the file.
        what: what the file is, for the message (``"config file"``, ``"results store"``).
        error: the error class to raise.
        where: how the messages name the file (default ``"{what} {path}"``).

    Returns:
        The file's stat.

    Raises:
        GscError (``error``): the file is missing, cannot be stat'ed, or is a FIFO, a device, a socket or a
            directory; one line naming it.
    """
    where = where or f"{what} {path}"
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise error(f"{where} does not exist") from None
    except OSError as exc:
        raise error(f"cannot read {where}: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise error(f"{where} is {file_kind(st.st_mode)}, not a regular file")
    return st


@contextlib.contextmanager
def open_regular(path: str | os.PathLike, what: str, error: ErrorType = InputFileError,
                 where: str | None = None) -> Iterator[IO[bytes]]:
    """Open a regular file for reading in binary, refusing any other kind first.

    The file is opened with ``O_NONBLOCK`` and checked again on the open descriptor, so that a FIFO swapped in
    between the check and the open does not block (and is refused).

    Raises:
        GscError (``error``): as :func:`check_regular_file`, or the file cannot be opened.
    """
    where = where or f"{what} {path}"
    check_regular_file(path, what, error, where)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC | getattr(os, "O_NOCTTY", 0))
    except OSError as exc:
        raise error(f"cannot read {where}: {exc.strerror or exc}") from None
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            raise error(f"{where} is {file_kind(mode)}, not a regular file")
        f = os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise
    with f:
        yield f


def read_bytes(path: str | os.PathLike, what: str, max_bytes: int = MAX_TEXT_BYTES,
               error: ErrorType = InputFileError, where: str | None = None) -> bytes:
    """A regular file's bytes, at most ``max_bytes`` of them.

    Raises:
        GscError (``error``): not a regular file, unreadable, or larger than ``max_bytes``.
    """
    where = where or f"{what} {path}"
    with open_regular(path, what, error, where) as f:
        try:
            data = f.read(max_bytes + 1)
        except OSError as exc:
            raise error(f"cannot read {where}: {exc.strerror or exc}") from None
    if len(data) > max_bytes:
        raise error(f"{where} is larger than {_size(max_bytes)}, more than this reader takes")
    return data


def read_text(path: str | os.PathLike, what: str, max_bytes: int = MAX_TEXT_BYTES,
              error: ErrorType = InputFileError, where: str | None = None) -> str:
    """A regular file's text, decoded as UTF-8.

    Raises:
        GscError (``error``): as :func:`read_bytes`, or the bytes are not UTF-8.
    """
    where = where or f"{what} {path}"
    data = read_bytes(path, what, max_bytes, error, where)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise error(f"{where} is not UTF-8 text (byte 0x{data[exc.start]:02x} at offset {exc.start})") \
            from None


def nesting_depth(value: Any) -> int:
    """How deep lists and dicts nest in ``value`` (a scalar: 0, ``[]``: 1), without recursion."""
    deepest = 0
    stack = [(value, 1)]
    while stack:
        x, d = stack.pop()
        if isinstance(x, dict):
            items: Any = x.values()
        elif isinstance(x, list):
            items = x
        else:
            continue
        deepest = max(deepest, d)
        stack.extend((v, d + 1) for v in items)
    return deepest


def _check_depth(data: Any, where: str, max_depth: int, error: ErrorType) -> Any:
    if nesting_depth(data) > max_depth:
        raise error(f"{where} nests lists or tables deeper than {max_depth} levels")
    return data


def _int_too_long(exc: ValueError) -> bool:
    return "integer string conversion" in str(exc)


def parse_json(text: str, where: str, max_depth: int = MAX_DEPTH, error: ErrorType = InputFileError) -> Any:
    """JSON text to values, with the limits of :func:`load_json`; ``where`` names the text in messages.

    Raises:
        GscError (``error``): not valid JSON, nested deeper than ``max_depth``, an integer of more than
            :data:`MAX_INT_DIGITS` digits.
    """
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise error(f"{where} is not valid JSON (line {exc.lineno} column {exc.colno}: {exc.msg})") from None
    except (RecursionError, ValueError) as exc:
        raise _parse_error(exc, "JSON", where, max_depth, error) from None
    return _check_depth(data, where, max_depth, error)


def _parse_error(exc: RecursionError | ValueError, fmt: str, where: str, max_depth: int, error: ErrorType) -> GscError:
    """The one-line error for a parser's RecursionError or ValueError: too deep, an integer of too many digits
    (the parsers read integers with int(), which refuses more digits than sys.get_int_max_str_digits()), or
    otherwise not valid ``fmt``."""
    if isinstance(exc, RecursionError):
        return error(f"{where} nests lists or tables deeper than {max_depth} levels")
    if isinstance(exc, ValueError) and _int_too_long(exc):
        return error(f"{where} holds an integer of more than {sys.get_int_max_str_digits() or MAX_INT_DIGITS} "
                     "digits")
    return error(f"{where} is not valid {fmt} ({' '.join(str(exc).split())})")


def load_json(path: str | os.PathLike, what: str, max_bytes: int = MAX_TEXT_BYTES, max_depth: int = MAX_DEPTH,
              error: ErrorType = InputFileError, where: str | None = None) -> Any:
    """Read a JSON file: a regular file of at most ``max_bytes``, UTF-8, nested at most ``max_depth`` deep.

    Args:
        path: the file.
        what: what it is, for the messages (``"results store"``): ``"{what} {path} is not valid JSON (...)"``.
        max_bytes: the largest file read.
        max_depth: the deepest nesting of objects and lists.
        error: the error class to raise.
        where: how the messages name the file (default ``"{what} {path}"``).

    Returns:
        The file's value.

    Raises:
        GscError (``error``): one line naming the file and what is wrong with it.
    """
    where = where or f"{what} {path}"
    return parse_json(read_text(path, what, max_bytes, error, where), where, max_depth, error)


def load_toml(path: str | os.PathLike, what: str, max_bytes: int = MAX_TEXT_BYTES, max_depth: int = MAX_DEPTH,
              error: ErrorType = InputFileError, where: str | None = None) -> dict[str, Any]:
    """Read a TOML file with the limits of :func:`load_json`.

    Raises:
        GscError (``error``): one line naming the file and what is wrong with it.
    """
    where = where or f"{what} {path}"
    text = read_text(path, what, max_bytes, error, where)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{where} is not valid TOML ({exc})") from None
    except (RecursionError, ValueError) as exc:
        raise _parse_error(exc, "TOML", where, max_depth, error) from None
    return _check_depth(data, where, max_depth, error)


def finite_or_none(x: Any) -> Any:
    """``x`` with every NaN or infinite float (NumPy's too) replaced by None, at any depth; tuples become lists,
    NumPy scalars and arrays Python values."""
    if isinstance(x, dict):
        return {k: finite_or_none(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [finite_or_none(v) for v in x]
    if isinstance(x, np.ndarray):
        return finite_or_none(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    return x


def json_text(obj: Any, indent: int | None = 2) -> str:
    """Standard JSON (RFC 8259) of ``obj``: a NaN or an infinity, which JSON has no token for, is written as
    ``null`` (no value), never as the bare ``NaN`` or ``Infinity`` a strict reader refuses.

    Raises:
        TypeError: ``obj`` holds a value JSON cannot hold (as ``json.dumps``).
    """
    return json.dumps(finite_or_none(obj), indent=indent, allow_nan=False)


_NPZ_ERRORS = (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zipfile.LargeZipFile, zlib.error)


def load_npz(path: str | os.PathLike, what: str, max_bytes: int = MAX_NPZ_BYTES,
             error: ErrorType = InputFileError, where: str | None = None) -> dict[str, np.ndarray]:
    """Read the arrays of an ``.npz`` (no pickles), every array's header checked before any array is allocated.

    An array whose ``.npy`` header declares more bytes than its member of the zip holds (a damaged or hostile
    header that would allocate, say, 64 GiB), members that together hold more than ``max_bytes``, an object
    array, or a member that is not an ``.npy`` are refused.

    Returns:
        Array name (without ``.npy``) -> array.

    Raises:
        GscError (``error``): one line naming the file (and the array) and what is wrong.
    """
    where = where or f"{what} {path}"
    with open_regular(path, what, error, where) as f:
        try:
            with zipfile.ZipFile(f) as z:
                infos = z.infolist()
                total = sum(i.file_size for i in infos)
                if total > max_bytes:
                    raise error(f"{where}: its arrays hold {_size(total)}, more than the {_size(max_bytes)} this "
                                "reader takes")
                for info in infos:
                    _check_npy_member(z, info, where, error)
            f.seek(0)
            with np.load(f, allow_pickle=False) as npz:
                return {k: npz[k] for k in npz.files}
        except GscError:
            raise
        except _NPZ_ERRORS as exc:
            raise error(f"{where}: not a readable {what} ({type(exc).__name__}: {' '.join(str(exc).split())})") \
                from None


def _check_npy_member(z: zipfile.ZipFile, info: zipfile.ZipInfo, where: str, error: ErrorType) -> None:
    """One member of an ``.npz``: an ``.npy`` whose header declares no more bytes than the member holds."""
    name = info.filename
    if not name.endswith(".npy"):
        raise error(f"{where}: member {name!r} is not an array (.npy)")
    with z.open(info) as m:
        version = np.lib.format.read_magic(m)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(m)
        elif version == (2, 0):
            shape, _, dtype = np.lib.format.read_array_header_2_0(m)
        else:
            raise error(f"{where}: array {name[:-4]!r} has .npy format version {version[0]}.{version[1]}, which "
                        "this reader does not take (1.0 or 2.0)")
        header = m.tell()
    if dtype.hasobject:
        raise error(f"{where}: array {name[:-4]!r} holds Python objects (a pickle); only plain arrays are read")
    declared = math.prod(shape) * dtype.itemsize
    if declared > info.file_size - header:
        raise error(f"{where}: array {name[:-4]!r} declares shape {tuple(shape)} of {dtype} ({_size(declared)}), "
                    f"more than the {_size(max(0, info.file_size - header))} its file holds")


__all__ = ["MAX_DEPTH", "MAX_NPZ_BYTES", "MAX_TEXT_BYTES", "check_regular_file", "finite_or_none", "json_text",
           "load_json", "load_npz", "load_toml", "nesting_depth", "open_regular", "parse_json", "read_bytes",
           "read_text"]
