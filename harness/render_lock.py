"""One render per data set folder (issue 20): the folder's lock file, held while a render writes it.

A user's `hhcal render` into a folder another render is writing is refused at once with the holder
(RenderBusy); the content-addressed cache (harness.render.render_cached, used by the test workers and
sweeps) waits for the holder instead and then finds its data set complete.
"""
from __future__ import annotations

import contextlib
import os
import platform
import sys
import time
from pathlib import Path

from common.errors import HhcalError
from common.outputs import LOCK


class RenderBusy(HhcalError):
    """Another render holds the output folder."""


@contextlib.contextmanager
def render_lock(out_dir: Path, *, wait: bool = False, progress: bool = False):
    """Hold the folder's lock file for the duration of a render, or refuse at once (wait=False,
    a user's `hhcal render`); wait=True (the content-addressed cache, render_cached) waits for the
    holder to end instead, and says so on stderr with progress.

    flock: the kernel drops the lock when its process ends, however it ends, so the lock of a
    killed render is free at once (its stale file is simply taken over). The file is removed on
    release; a render that opened it just before is told apart by its inode and opens it again."""
    import fcntl

    path = out_dir / LOCK
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 200, 0).decode("utf-8", "replace").strip() or "unknown process"
            if not wait:
                os.close(fd)
                raise RenderBusy(f"{out_dir}: another render is writing this folder ({holder}); wait for it to end "
                                 "or render into another folder") from None
            if progress:
                print(f"render: waiting for {holder}, which is rendering {out_dir}", file=sys.stderr, flush=True)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX)              # blocks until the holder releases or dies
            except BaseException:
                os.close(fd)
                raise
        try:
            mine = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            mine = False
        if mine:
            break
        os.close(fd)
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"pid {os.getpid()} on {platform.node()} since "
                  f"{time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())}\n".encode(), 0)
    try:
        yield
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)
        os.close(fd)
