"""Atomic file output and small I/O helpers shared by every stage.

Every file the tool writes goes through :func:`atomic_write` (or one of the
helpers built on it): the content is written to a temporary file in the target
directory and renamed into place, so an interrupted run never leaves a
half-written file that a later run would read back.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, BinaryIO, Iterator

import numpy as np

from scape_core.errors import InputError
from scape_core.validate import read_text


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it onto ``path``.

    The temporary file keeps ``path``'s suffix (or ``suffix``) so that writers which
    pick the format from the extension (trimesh, imageio, numpy) still work.
    On an exception the temporary file is removed and ``path`` is untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sfx = suffix if suffix is not None else "".join(path.suffixes[-1:])
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".part{sfx}", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.chmod(tmp_path, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual permissions
        os.replace(tmp_path, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def write_json(path: str | os.PathLike, obj: Any) -> None:
    """Write ``obj`` as indented, key-sorted JSON, atomically (numpy values allowed)."""
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=json_default) + "\n")


def read_json(path: str | os.PathLike, expect: type | None = None) -> Any:
    """Read a JSON file, raising :class:`InputError` naming the file on failure.

    With ``expect`` (``dict`` or ``list``) the top-level value must be of that type."""
    path = Path(path)
    text = read_text(path, "JSON file")
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    except RecursionError:
        raise InputError(f"{path}: not valid JSON (nested too deeply)") from None
    except ValueError as exc:  # an integer of more digits than Python converts
        raise InputError(f"{path}: not valid JSON ({exc})") from None
    if expect is not None and not isinstance(data, expect):
        want = {dict: "an object ({...})", list: "a list ([...])"}.get(expect, expect.__name__)
        raise InputError(f"{path}: expected {want} at the top level, got {type(data).__name__}")
    return data


def save_npz(path: str | os.PathLike, **arrays: Any) -> None:
    """Save arrays to an uncompressed ``.npz`` atomically, with deterministic bytes.

    ``numpy.savez`` stamps every member with the current time; this writer uses a
    fixed timestamp and sorted member names, so the same arrays give the same file
    (the determinism tests compare files byte for byte). ``numpy.load`` reads it.
    """
    import zipfile

    with atomic_path(path, suffix=".npz") as tmp:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as zf:
            for name in sorted(arrays):
                info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
                info.external_attr = 0o644 << 16
                arr = np.asanyarray(arrays[name])
                # streamed, no in-memory copy; ZIP64 only where the member may pass 2 GiB
                with zf.open(info, "w", force_zip64=arr.nbytes > 2**31 - 2**24) as member:
                    np.lib.format.write_array(member, arr, allow_pickle=False)


def load_npz(path: str | os.PathLike | bytes | bytearray | memoryview | BinaryIO, required: tuple[str, ...] = (),
             name: str | None = None) -> dict[str, np.ndarray]:
    """Load every array of an ``.npz``; :class:`InputError` names the file and missing keys.

    ``path`` may also be the file's content (bytes) or a binary file object, e.g. an NPZ sent
    to another machine; ``name`` is what error messages call it then (default ``<NPZ bytes>``)."""
    import io

    if isinstance(path, (bytes, bytearray, memoryview)):
        source: Any = io.BytesIO(path)
        path = name or "<NPZ bytes>"
    elif hasattr(path, "read"):
        source = path
        path = name or getattr(path, "name", None) or "<NPZ stream>"
    else:
        source = path = Path(path)
    try:
        with np.load(source, allow_pickle=False) as data:
            out = {k: data[k] for k in data.files}
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    except Exception as exc:  # zipfile.BadZipFile, ValueError, OSError
        raise InputError(f"{path}: not a readable NPZ file ({exc})") from None
    missing = [k for k in required if k not in out]
    if missing:
        raise InputError(f"{path}: missing field(s) {', '.join(missing)}")
    return out
