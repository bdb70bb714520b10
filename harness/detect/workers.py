"""Worker processes for a data set's images: each image detected in one of a few `python -m
harness.detect.workers` processes (started like the finder server, so no caller's main module is
re-imported, and with one BLAS thread each), results handed back in image order.

A worker gets its task (batch.BlindTask or SeededTask: the board and what detection needs) once,
then (index, path) requests, and answers each with ("ok", ImageResult) or ("error", exception).
Images are independent and each image's board search starts from OpenCV's initial random state
(finders.search_fresh), so the results are those of a serial run.
"""
from __future__ import annotations

import os
import selectors
import subprocess
import sys
from pathlib import Path

from .finder_server import _recv, _send

THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _start(jobs):
    root = str(Path(__file__).resolve().parents[2])
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
    env.update({k: "1" for k in THREAD_ENV})
    return [subprocess.Popen([sys.executable, "-m", "harness.detect.workers"], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, env=env, cwd=root) for _ in range(jobs)]


def run_parallel(task, paths, jobs):
    """Yield task's ImageResult for every path, in order, from `jobs` worker processes."""
    procs = _start(jobs)
    sel = selectors.DefaultSelector()
    results, pending, nxt, cursor = [None] * len(paths), {}, 0, 0
    try:
        for p in procs:
            _send(p.stdin, task)
            sel.register(p.stdout, selectors.EVENT_READ, p)
        for p in procs:
            if nxt < len(paths):
                _send(p.stdin, (nxt, str(paths[nxt])))
                pending[p], nxt = nxt, nxt + 1
        while cursor < len(paths):
            for key, _ in sel.select():
                p = key.data
                try:
                    status, value = _recv(p.stdout)
                except EOFError as exc:
                    raise RuntimeError(f"detection worker failed: {exc}") from None
                if status != "ok":
                    raise value
                results[pending.pop(p)] = value
                if nxt < len(paths):
                    _send(p.stdin, (nxt, str(paths[nxt])))
                    pending[p], nxt = nxt, nxt + 1
            while cursor < len(paths) and results[cursor] is not None:
                yield results[cursor]
                results[cursor] = None          # handed on: not kept twice
                cursor += 1
    finally:
        for p in procs:
            try:
                p.stdin.close()
            except OSError:
                pass
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()


def serve(inp, out) -> None:
    from .batch import detect_one
    task = _recv(inp)
    while True:
        try:
            i, path = _recv(inp)
        except EOFError:
            return
        try:
            reply = ("ok", detect_one(task, task.board, i, path))
        except Exception as exc:                # noqa: BLE001 - raised again in the caller
            reply = ("error", exc)
        _send(out, reply)


if __name__ == "__main__":
    proto = os.fdopen(os.dup(1), "wb")          # answers on a private copy of stdout
    os.dup2(2, 1)
    serve(sys.stdin.buffer, proto)
