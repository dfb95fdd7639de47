"""One writer per run folder: `RunFolderLock`, held by every command that writes a run.

The lock is an `flock` on `.boxgrasp.lock` inside the folder; the file names its holder (pid,
command, start time). The kernel drops an flock when its process ends, however it ends, so a
killed run leaves no stale lock: the next run takes it over and says whose it was. A second run
that finds the lock held refuses at once and writes nothing into the folder. The holder removes
the file when it is done; a run that has just locked a file the holder removed sees that its
file is no longer the folder's and locks again. Within one process the lock nests (a command
that holds it may call `run_eval`, which takes it too).
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import sys
import time
from pathlib import Path

from tasks.exceptions import ConfigError, RunFolderInUseError

__all__ = ["RunFolderLock", "LOCK_FILE"]

LOCK_FILE = ".boxgrasp.lock"

_HELD: dict[Path, int] = {}  # folders this process holds: how many acquires are open


class RunFolderLock:
    """Exclusive use of run folder `folder` (created if missing) for this process.

    flag: how the command line names the folder, for messages ("--out", "RUN_FOLDER").
    After `acquire`, `taken_over` describes the holder a killed run left in the lock file
    (None when the folder was free). `release` removes the lock file, and the folder too when
    this lock created it and nothing was written into it.
    """

    def __init__(self, folder: str | os.PathLike, *, flag: str = "--out") -> None:
        self.folder = Path(folder)
        self.flag = flag
        self.taken_over: str | None = None
        self._fd: int | None = None
        self._created = False
        self._nested = False

    def acquire(self) -> RunFolderLock:
        """Take the lock, or raise RunFolderInUseError (another live run holds it) or
        ConfigError (the folder cannot be made or written)."""
        folder = self.folder
        key = folder.resolve()
        if key in _HELD:  # this process holds it already (a command around run_eval)
            _HELD[key] += 1
            self._nested = True
            return self
        if folder.exists() and not folder.is_dir():
            raise ConfigError(
                f"{self.flag} {folder} is a file, not a folder; choose another {self.flag}"
            )
        self._created = not folder.exists()
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(
                f"cannot create the output folder {folder} ({exc}); choose another {self.flag}"
            ) from exc
        path = folder / LOCK_FILE
        while True:
            try:
                fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as exc:
                self._remove_if_created()
                raise ConfigError(
                    f"cannot write into {folder} ({exc}); choose another {self.flag}"
                ) from exc
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = _read_holder(fd)
                os.close(fd)
                raise RunFolderInUseError(
                    f"{folder} is in use by another run ({holder}); wait for it to end or "
                    f"choose another {self.flag}"
                ) from None
            except OSError as exc:
                os.close(fd)
                raise ConfigError(
                    f"cannot lock {path} ({exc}); choose another {self.flag}"
                ) from exc
            if _same_file(fd, path):
                break
            os.close(fd)  # the holder removed this file as we locked it: lock the new one
        previous = _read_holder(fd)
        self.taken_over = previous or None
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, _holder_line().encode(), 0)
        except OSError as exc:
            os.close(fd)
            raise ConfigError(f"cannot write {path} ({exc}); choose another {self.flag}") from exc
        self._fd = fd
        _HELD[key] = 1
        return self

    def release(self) -> None:
        """Remove the lock file and let the lock go (idempotent)."""
        if self._nested:
            self._nested = False
            _HELD[self.folder.resolve()] -= 1
            return
        if self._fd is None:
            return
        del _HELD[self.folder.resolve()]
        try:
            (self.folder / LOCK_FILE).unlink()
        except OSError:
            pass  # a read-only or vanished folder: the kernel still drops the lock below
        os.close(self._fd)
        self._fd = None
        self._remove_if_created()

    def _remove_if_created(self) -> None:
        if self._created:
            try:
                self.folder.rmdir()  # only succeeds while empty: a refused run leaves nothing
            except OSError:
                pass

    def __enter__(self) -> RunFolderLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


def _holder_line() -> str:
    name = Path(sys.argv[0]).name if sys.argv else "python"
    name = "boxgrasp" if name == "cli.py" else name  # python -m tasks.cli
    command = " ".join([name, *sys.argv[1:]])
    return json.dumps(
        {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "command": command[:300],
            "since": time.strftime("%Y-%m-%d %H:%M:%S"),
        }
    )


def _read_holder(fd: int) -> str:
    """'pid N on HOST, `COMMAND`, since TIME' from the lock file, or '' when it is empty."""
    try:
        text = os.pread(fd, 4096, 0).decode(errors="replace").strip()
    except OSError:
        return ""
    if not text:
        return ""
    try:
        h = json.loads(text)
        return f"pid {h['pid']} on {h['host']}, `{h['command']}`, since {h['since']}"
    except (ValueError, KeyError, TypeError):
        return f"lock file {text[:80]!r}"


def _same_file(fd: int, path: Path) -> bool:
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return False
    mine = os.fstat(fd)
    return (mine.st_dev, mine.st_ino) == (st.st_dev, st.st_ino)
