"""Input checks every reader and command shares: files that must be readable text or bytes,
output paths that must be writable folders, arrays that must be finite, and requests whose
memory must fit under a documented limit.

Each check raises :class:`~scape_core.errors.InputError` with a one-line message that names the
file (or flag), the field and what was expected; the CLI prints it and exits 2.

The memory limit is ``SCAPE_MAX_MEMORY_GB`` (GiB, default 8): a request whose estimated peak
memory exceeds it is refused before any work starts, naming the estimate and the setting.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from scape_core.errors import InputError

#: default of ``SCAPE_MAX_MEMORY_GB``: the largest estimated peak memory a request may need (GiB)
DEFAULT_MAX_MEMORY_GB = 8.0


def max_memory_bytes() -> int:
    """The memory limit in bytes: ``SCAPE_MAX_MEMORY_GB`` (GiB, a positive number) or the default."""
    raw = os.environ.get("SCAPE_MAX_MEMORY_GB")
    if raw is None or raw.strip() == "":
        return int(DEFAULT_MAX_MEMORY_GB * 2**30)
    try:
        gb = float(raw)
    except ValueError:
        gb = math.nan
    if not (math.isfinite(gb) and gb > 0):
        raise InputError(f"SCAPE_MAX_MEMORY_GB={raw!r}: expected a positive number of GiB")
    return int(gb * 2**30)


def check_memory(where: str, nbytes: float, what: str) -> None:
    """InputError when a request's estimated peak memory ``nbytes`` exceeds the limit.

    ``where`` names the flag or field that set the size, ``what`` describes the request
    (e.g. ``"900000 frames of 52 markers"``)."""
    limit = max_memory_bytes()
    if not math.isfinite(nbytes) or nbytes > limit:
        est = "unbounded" if not math.isfinite(nbytes) else f"about {nbytes / 2**30:.3g} GiB"
        raise InputError(f"{where}: {what} would need {est} of memory, over the limit of "
                         f"{limit / 2**30:.3g} GiB (set SCAPE_MAX_MEMORY_GB to raise it)")


def is_int(v: Any) -> bool:
    """True for a Python or numpy integer (not a bool)."""
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def is_finite_number(v: Any) -> bool:
    """True for a finite Python or numpy number (not a bool; an integer too large for a float is not)."""
    try:
        return (isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))
                and math.isfinite(v))
    except OverflowError:
        return False


def check_count(where: str, v: Any, low: int, high: int) -> int:
    """``v`` as an int when it is an integer in [low, high]; InputError otherwise."""
    if not is_int(v) or not low <= v <= high:
        raise InputError(f"{where}: expected an integer from {low} to {high}, got {v!r}")
    return int(v)


def check_real(where: str, v: Any, low: float = -math.inf, high: float = math.inf,
               low_open: bool = False) -> float:
    """``v`` as a float when it is a finite number in [low, high] ((low, high] with ``low_open``)."""
    if not (is_finite_number(v) and (v > low if low_open else v >= low) and v <= high):
        rng = f"{'>' if low_open else '>='} {low:g}" if math.isfinite(low) else ""
        if math.isfinite(high):
            rng = f"{rng} and <= {high:g}" if rng else f"<= {high:g}"
        raise InputError(f"{where}: expected a finite number{' ' + rng if rng else ''}, got {v!r}")
    return float(v)


def check_finite(where: str, a: np.ndarray) -> np.ndarray:
    """``a`` unchanged when every value is finite; InputError naming how many are not."""
    a = np.asarray(a)
    if a.dtype.kind in "fc":
        bad = ~np.isfinite(a)
        if bad.any():
            raise InputError(f"{where}: {int(bad.sum())} of {a.size} values are NaN or infinite")
    return a


def check_learned(where: str, what: str, a: np.ndarray, cause: str) -> None:
    """InputError when a learned array ``a`` has NaN or infinite values, naming ``what`` and the
    likely ``cause``: a model that fails it is never written."""
    a = np.asarray(a)
    bad = ~np.isfinite(a)
    if bad.any():
        raise InputError(f"{where}: the learned {what} have {int(bad.sum())} of {a.size} values NaN or infinite "
                         f"(likely cause: {cause}); no model was written")


def read_bytes(path: str | os.PathLike, what: str = "file") -> bytes:
    """The bytes of ``path``; InputError when it is missing, a folder or unreadable."""
    path = Path(path)
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a folder, expected a {what}") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read the {what} ({exc.strerror or exc})") from None


def read_text(path: str | os.PathLike, what: str = "text file") -> str:
    """The UTF-8 text of ``path``; InputError when it is missing, a folder, binary or not UTF-8."""
    path = Path(path)
    data = read_bytes(path, what)
    if b"\x00" in data:
        raise InputError(f"{path}: binary data (NUL bytes), expected a {what}")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: not UTF-8 text at byte {exc.start}, expected a {what}") from None


def read_toml(path: str | os.PathLike, what: str = "TOML file") -> dict[str, Any]:
    """The parsed TOML of ``path``; InputError for a missing, folder, binary or non-UTF-8 file and
    for TOML that does not parse (including numbers too long to convert and nesting too deep)."""
    import tomllib

    path = Path(path)
    text = read_text(path, what)
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: not valid TOML ({exc})") from None
    except (ValueError, RecursionError) as exc:  # an integer of more digits than Python converts
        raise InputError(f"{path}: not valid TOML ({str(exc)[:80] or 'nested too deeply'})") from None


def check_output_dir(path: str | os.PathLike, flag: str = "--out") -> Path:
    """``path`` as a Path once it is, or can be made, a writable folder (nothing is created).

    Refused, before any work starts: a path that is an existing file, a path under a file, a
    path whose nearest existing folder is not writable."""
    path = Path(path)
    for p in (path, *path.parents):
        if p.exists() or p.is_symlink():
            if not p.is_dir():
                where = "is a file" if p == path else f"lies under the file {p}"
                raise InputError(f"{flag} {path}: {where}; expected a folder (or a path where one can be made)")
            if not os.access(p, os.W_OK | os.X_OK):
                raise InputError(f"{flag} {path}: {'the folder' if p == path else f'the folder {p}'} is not writable")
            break
    return path


def check_output_file(path: str | os.PathLike, flag: str = "--out") -> Path:
    """``path`` as a Path once a file can be written there: not a folder, its folder writable."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{flag} {path}: is a folder, expected a file name")
    for p in path.parents:
        if p.exists() and not p.is_dir():
            raise InputError(f"{flag} {path}: lies under the file {p}; expected a file name in a folder")
    check_output_dir(path.parent, flag=flag)
    return path
