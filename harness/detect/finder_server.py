"""Run the board finders (finders.search) in a fresh process per image, so that one image's result does not
depend on the images searched before it: the reference that finders.search_fresh (which blind
detection uses, without a process per image; issue 19) is checked against (tests/test_finder_state.py),
and blind.ISOLATE's way.

OpenCV's findChessboardCornersSB keeps state between calls inside a process: measured on a render
of this project, an image was missed after 19 other images had been searched and found when
searched alone or after fewer (with one thread and OpenCL off alike). A server process imports
OpenCV and searches nothing itself; for each request it forks a child that runs the finders,
writes the result back and exits, so every search starts from the same clean state.

The server is started on first use (`python -m harness.detect.finder_server`, talking over its stdin and
stdout), one per process, and stopped at exit. Messages are pickles with an 8-byte length.
"""
from __future__ import annotations

import atexit
import os
import pickle
import struct
import subprocess
import sys
from pathlib import Path

_SERVER = None


def _send(f, obj) -> None:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    f.write(struct.pack("<Q", len(data)) + data)
    f.flush()


def _recv(f):
    head = f.read(8)
    if len(head) < 8:
        raise EOFError("finder server closed")
    (n,) = struct.unpack("<Q", head)
    data = f.read(n)
    if len(data) < n:
        raise EOFError("finder server closed mid-message")
    return pickle.loads(data)


def _stop() -> None:
    global _SERVER
    if _SERVER is not None:
        try:
            _SERVER.stdin.close()
            _SERVER.wait(timeout=10)
        except Exception:  # noqa: BLE001 - best effort at exit
            _SERVER.kill()
        _SERVER = None


def _server():
    global _SERVER
    if _SERVER is None or _SERVER.poll() is not None:
        root = str(Path(__file__).resolve().parents[2])
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
        _SERVER = subprocess.Popen([sys.executable, "-m", "harness.detect.finder_server"], stdin=subprocess.PIPE,
                                   stdout=subprocess.PIPE, env=env, cwd=root)
        atexit.register(_stop)
    return _SERVER


def find(img8, board, valid=None, names=None):
    """finders.search(img8, board, valid=valid) run in a fresh child of the server: (grid or None, name);
    names: only the finders of FINDERS so named, in FINDERS' order (None: all)."""
    srv = _server()
    try:
        _send(srv.stdin, (img8, board, valid, names))
        status, value = _recv(srv.stdout)
    except (EOFError, BrokenPipeError, OSError) as exc:
        _stop()
        raise RuntimeError(f"board finder process failed: {exc}") from exc
    if status != "ok":
        raise RuntimeError(f"board finder failed: {value}")
    return value


def serve(inp, out) -> None:
    from harness.detect.finders import FINDERS, search      # imports OpenCV; searches nothing here
    while True:
        try:
            request = _recv(inp)
        except EOFError:
            return
        pid = os.fork()
        if pid == 0:                                # child: search, answer, exit
            try:
                try:
                    img8, board, valid, names = request
                    chosen = FINDERS if names is None else tuple(f for f in FINDERS if f[0] in names)
                    reply = ("ok", search(img8, board, chosen, valid))
                except Exception as exc:            # noqa: BLE001 - reported to the caller
                    reply = ("error", f"{type(exc).__name__}: {exc}")
                _send(out, reply)
            finally:
                os._exit(0)
        _, code = os.waitpid(pid, 0)
        if code != 0:
            _send(out, ("error", f"finder process exited with status {code}"))


if __name__ == "__main__":
    # answers go to a private copy of stdout; whatever a library prints goes to stderr instead
    proto = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    serve(sys.stdin.buffer, proto)
