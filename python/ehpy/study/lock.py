"""One study per output directory at a time: an exclusive lock on DIR/.lock (holding the pid), and
the clean-up of temporaries a killed study left (every temporary in a directory whose lock we
hold is stale)."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

from ..errors import ScenarioError

try:
    import fcntl
except ImportError:  # Windows: no advisory locks; one study per --out is then the user's care
    fcntl = None  # type: ignore[assignment]

LOCK = ".lock"


def check_out_dir(outdir: Path) -> None:
    """Refuses, before any work, an output directory that is a file, sits under a file or cannot
    be created or written (the command line's check), then creates it."""
    from ..result import check_out_dir as check
    check("--out", outdir)
    try:
        outdir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ScenarioError("--out", "--out", str(outdir), f"cannot create the directory ({e.strerror})") from None


@contextlib.contextmanager
def study_lock(outdir: Path) -> Iterator[None]:
    """Holds DIR/.lock for the study's lifetime; a second study into DIR gets a ScenarioError."""
    if fcntl is None:
        yield
        return
    path = outdir / LOCK
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            try:
                pid = os.read(fd, 32).decode(errors="replace").strip() or "?"
            finally:
                os.close(fd)
            raise ScenarioError("--out", "--out", str(outdir), f"is in use by another study (pid {pid}); wait "
                                "for it to end or choose another --out") from None
        # the holder before us may have removed the file after we opened it: lock the one on disk
        try:
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        remove_stale_temporaries(outdir)
        yield
    finally:
        with contextlib.suppress(OSError):
            os.unlink(path)
        os.close(fd)


def remove_stale_temporaries(outdir: Path) -> None:
    """Removes the temporaries of atomic writes (``.NAME.XXXX.ext``) a killed study left."""
    for d in (outdir, outdir / "chunks"):
        if not d.is_dir():
            continue
        for f in d.iterdir():
            if f.name.startswith(".") and f.name != LOCK and f.name.count(".") >= 2 and f.is_file():
                with contextlib.suppress(OSError):
                    f.unlink()
