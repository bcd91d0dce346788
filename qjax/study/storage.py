"""Files that cannot be half-written, raced or silently lost.

* :func:`check_writable` probes an output folder *before* anything is computed.
* :func:`write_atomic` writes to a temp file unique to this process and renames it over the
  target, so a reader sees the old file or the new one, never a part. On a full disk it removes
  its temp file and raises :class:`DiskFull` (one line: the folder, the size, the free space).
* :class:`FolderLock` holds an exclusive ``fcntl.flock`` on ``DIR/.lock`` for as long as a
  process writes into ``DIR``; a second process gets one line naming the holder's PID.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import re
import shutil
import uuid
from pathlib import Path
from typing import Callable

from qjax.errors import ChunksMissing, ConfigError, DiskFull, FolderBusy, FolderError, QjaxError  # noqa: F401  (storage.DiskFull, ...)


def _mb(n: float) -> str:
    return f"{n / 2**20:.1f} MB"


def free_bytes(folder: Path) -> int:
    try:
        return shutil.disk_usage(folder).free
    except OSError:
        return 0


def check_writable(folder: str | Path, what: str = "--out") -> Path:
    """Create ``folder`` if needed and prove a file can be written there."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise ConfigError(f"{what} {folder}: exists and is not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".probe-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        probe.write_bytes(b"qjax")
        probe.unlink()
    except OSError as e:
        if e.errno == errno.ENOSPC:
            raise DiskFull(f"{what} {folder}: no space left on the device ({_mb(free_bytes(folder))} free)") from None
        raise ConfigError(f"{what} {folder}: cannot be written ({e.strerror or e})") from None
    return folder


def check_space(folder: Path, needed: int, what: str) -> None:
    free = free_bytes(folder)
    if needed > free:
        raise DiskFull(f"{folder}: {what} needs about {_mb(needed)} but only {_mb(free)} are free")


def temp_path(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}-{uuid.uuid4().hex[:8]}.tmp")


def write_atomic(path: Path, write: Callable[[Path], None]) -> None:
    """``write(tmp)`` then rename ``tmp`` over ``path``; no temp file survives a failure."""
    tmp = temp_path(path)
    try:
        write(tmp)
        os.replace(tmp, path)
    except OSError as e:
        size = tmp.stat().st_size if tmp.exists() else 0
        tmp.unlink(missing_ok=True)
        if e.errno == errno.ENOSPC:
            raise DiskFull(
                f"{path.parent}: no space left on the device while writing {path.name} "
                f"({_mb(size)} written, {_mb(free_bytes(path.parent))} free); free some space and run again with --resume"
            ) from None
        raise ConfigError(f"{path}: cannot be written ({e.strerror or e})") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_parquet(df, path: Path, metadata: dict | None = None) -> None:
    """A table as Parquet, atomically, with ``metadata`` (JSON) in the schema."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pandas(df, preserve_index=False)
    if metadata:
        meta = dict(table.schema.metadata or {})
        meta[b"qjax"] = json.dumps(metadata, default=str).encode()
        table = table.replace_schema_metadata(meta)
    write_atomic(path, lambda tmp: pq.write_table(table, tmp))


# a JSON string (kept as it is) or one of the non-finite tokens Python writes, outside strings
_TOKENS = re.compile(r'"(?:[^"\\]|\\.)*"|-?Infinity|NaN')
_STRICT = {"NaN": "null", "Infinity": "1e999", "-Infinity": "-1e999"}


def to_json(obj) -> str:
    """JSON text that a strict parser reads: RFC 8259 has no NaN or Infinity, which Python's
    ``json`` writes (and JavaScript's ``JSON.parse`` refuses). NaN is written as null (no value),
    +-inf as +-1e999, a number that Python, JavaScript and pandas read back as +-inf."""
    text = json.dumps(obj, indent=2, default=str)
    return _TOKENS.sub(lambda m: _STRICT.get(m[0], m[0]), text) + "\n"


def write_json(obj: dict, path: Path) -> None:
    write_atomic(path, lambda tmp: tmp.write_text(to_json(obj)))


def write_text(text: str, path: Path) -> None:
    write_atomic(path, lambda tmp: tmp.write_text(text))


def parquet_metadata(path: Path) -> dict | None:
    """The ``qjax`` metadata of a Parquet file (None when absent); raises ``ValueError`` when
    the file is not readable Parquet (truncated, not Parquet)."""
    import pyarrow.parquet as pq

    try:
        schema = pq.read_schema(path)
    except (OSError, ValueError) as e:  # pyarrow.ArrowInvalid is a ValueError
        raise ValueError(str(e).splitlines()[0] if str(e) else type(e).__name__) from None
    raw = (schema.metadata or {}).get(b"qjax")
    return None if raw is None else json.loads(raw)


def read_parquet(path: Path):
    """A Parquet table, or one line naming the file when it is not readable."""
    import pandas as pd

    try:
        return pd.read_parquet(path)
    except (OSError, ValueError) as e:
        raise ConfigError(f"{path}: not a readable Parquet file ({str(e).splitlines()[0] if str(e) else type(e).__name__}); rerun the sweep with --resume") from None


def read_json(path: Path) -> dict:
    try:
        obj = json.loads(Path(path).read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ConfigError(f"{path}: corrupt ({type(e).__name__}: {str(e).splitlines()[0]})") from None
    if not isinstance(obj, dict):
        raise ConfigError(f"{path}: corrupt (expected a JSON object)")
    return obj


def read_manifest(path: Path) -> dict:
    """A sweep folder's ``manifest.json``; a corrupt one is one line that says how to rebuild it."""
    try:
        return read_json(path)
    except ConfigError as e:
        if not Path(path).is_file():
            raise
        raise ConfigError(f"{e}; delete it and run the same qjax sweep with --resume to rebuild it from the chunks") from None


def frame_sha256(df) -> str:
    """A checksum of a table's columns and values (row hashes of pandas, index left out)."""
    import hashlib

    import pandas as pd

    h = hashlib.sha256(json.dumps([str(c) for c in df.columns]).encode())
    h.update(pd.util.hash_pandas_object(df, index=False).to_numpy().tobytes())
    return h.hexdigest()


def file_sha256(path: Path) -> str:
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class nothing_left_on_refusal:
    """``with nothing_left_on_refusal(out):`` a :class:`QjaxError` raised inside removes what
    was made in ``out`` when it was missing or empty before: its lock files, ``manifest.json``,
    an empty ``chunks/`` and the folder itself (a folder with finished chunks is kept, to resume;
    another process's lock, :class:`FolderBusy`, is never touched)."""

    def __init__(self, out: str | Path):
        self.out = Path(out)
        self.fresh = not self.out.exists() or (self.out.is_dir() and not any(self.out.iterdir()))

    def __enter__(self) -> Path:
        return self.out

    def __exit__(self, kind, err, tb) -> None:
        if not self.fresh or kind is None or not issubclass(kind, QjaxError) or issubclass(kind, FolderBusy):
            return
        chunks = self.out / "chunks"
        if chunks.is_dir() and any(chunks.glob("chunk-*.parquet")):
            return
        for p in [*self.out.glob(".lock*"), self.out / "manifest.json"]:
            p.unlink(missing_ok=True)
        for d in (chunks, self.out):
            try:
                d.rmdir()
            except OSError:
                pass


class FolderLock:
    """A lock on an output folder for the life of a ``with`` block (or the process): exclusive
    by default; ``shared=True`` for the shards of one sweep, which may run side by side but
    never beside an unsharded run or a merge. ``name`` picks another lock file (one per shard,
    so that a shard cannot run twice)."""

    def __init__(self, folder: Path, name: str = ".lock", shared: bool = False, blocking: bool = False):
        self.folder = Path(folder)
        self.path = self.folder / name
        self.shared, self.blocking = shared, blocking
        self.fd: int | None = None

    def __enter__(self) -> "FolderLock":
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        mode = (fcntl.LOCK_SH if self.shared else fcntl.LOCK_EX) | (0 if self.blocking else fcntl.LOCK_NB)
        try:
            fcntl.flock(fd, mode)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise FolderBusy(f"{self.folder}: in use by another qjax process (PID {holder}); wait for it to finish or choose another --out") from None
        if not self.shared:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self.fd = fd
        return self

    def __exit__(self, *exc) -> None:
        if self.fd is not None:
            fcntl.flock(self.fd, fcntl.LOCK_UN)
            os.close(self.fd)
            self.fd = None
