"""Reading the files a user names: one clear error for every way a file can be wrong.

`read_text(path, source)` refuses what is not a readable, regular, small UTF-8 text file (a
directory, a device such as /dev/zero, a FIFO, a symlink loop, a missing file, a binary or
non-UTF-8 file, a file above `MAX_INPUT_BYTES`) with an `InputError` that names `source` (the
file, or the option that named it: "--gains x.toml"); a UTF-8 byte-order mark is accepted.
`parse_toml(text, source)` parses TOML with the same kind of error, nesting too deep included.
`InputError` is a `ValueError`, so callers that catch ValueError keep working; the CLI turns it
into one line on stderr and exit status 2.
"""

from __future__ import annotations

import errno
import os
import stat
import tomllib
from pathlib import Path

MAX_INPUT_BYTES = 1 << 20  # 1 MiB: far above any scenario, sweep or tuning file


class InputError(ValueError):
    """Bad input: the message names the file (or option) and the key, and says what was
    expected. Nothing has been computed or written when it is raised."""


def read_text(
    path: str | os.PathLike, source: str | None = None, max_bytes: int | None = MAX_INPUT_BYTES
) -> str:
    """The text of the file `path`, refused with an `InputError` naming `source` (default: the
    path) unless it is an existing regular file of at most `max_bytes` bytes (None: any size,
    for files a command wrote itself) of UTF-8 text (a leading byte-order mark is dropped)."""
    if path is None or str(path) == "":
        raise InputError(f"{source or 'input'}: expected a file name, got an empty string")
    p = Path(path)
    where = source or str(p)
    try:
        st = os.stat(p)  # follows symlinks: a loop raises ELOOP
    except FileNotFoundError:
        raise InputError(f"{where}: no such file") from None
    except OSError as err:
        if err.errno == errno.ELOOP:
            raise InputError(f"{where}: a symbolic link loop, expected a file") from None
        raise InputError(f"{where}: cannot be read ({err.strerror})") from None
    if stat.S_ISDIR(st.st_mode):
        raise InputError(f"{where}: is a directory, expected a file")
    if not stat.S_ISREG(st.st_mode):
        raise InputError(f"{where}: is not a regular file (a device, FIFO or socket)")
    limit = max_bytes if max_bytes is not None else st.st_size
    if st.st_size > limit:
        raise InputError(f"{where}: {st.st_size} bytes, expected a text file of at most {limit}")
    try:
        with open(p, "rb") as fh:
            data = fh.read(limit + 1)
    except OSError as err:
        raise InputError(f"{where}: cannot be read ({err.strerror})") from None
    if len(data) > limit:
        raise InputError(f"{where}: expected a text file of at most {limit} bytes")
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        raise InputError(
            f"{where}: not UTF-8 text (byte {err.start} is {data[err.start]:#04x})"
        ) from None
    if "\x00" in text:
        raise InputError(f"{where}: holds NUL bytes, expected a text file")
    return text


def parse_toml(text: str, source: str) -> dict:
    """The TOML document `text`, or an `InputError` naming `source` (syntax, or nesting deeper
    than the parser can follow)."""
    try:
        return tomllib.loads(text)
    except (tomllib.TOMLDecodeError, ValueError) as err:
        raise InputError(f"{source}: not valid TOML: {err}") from None
    except RecursionError:
        raise InputError(f"{source}: not valid TOML: arrays or tables nested too deep") from None


def read_toml(path: str | os.PathLike, source: str | None = None) -> tuple[dict, str]:
    """(document, text) of the TOML file `path`; errors name `source` (default: the path)."""
    text = read_text(path, source)
    return parse_toml(text, source or str(path)), text


def shown(value, limit: int = 60) -> str:
    """A short repr of `value` for an error message (long lists and deep nesting cut short)."""
    try:
        r = repr(value)
    except RecursionError:
        return f"a deeply nested {type(value).__name__}"
    return r if len(r) <= limit else r[: limit - 3] + "..."
