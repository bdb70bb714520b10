"""Executors: a local process pool or a Dask cluster running cells (each in a worker, one BLAS thread)."""
from __future__ import annotations

import concurrent.futures as cf
import json
import multiprocessing
import os
import threading
import time
import traceback

from harness.sweep.cells import canonical_json, study_kwargs
from harness.sweep.factors import SweepError

THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
PARENT_CHECK_S = 0.25        # how often a pool worker checks that the sweep that started it is alive


# --- running one cell -------------------------------------------------------------------------------

def run_pipeline_cell(study: dict, cell_dir: str) -> dict:
    """The default cell function: harness.pipeline.run_study into cell_dir; returns the summary."""
    from harness.pipeline import StudyConfig, run_study

    return run_study(StudyConfig(**study_kwargs(study)), cell_dir, quiet=True)


def _limit_threads():
    for k in THREAD_ENV:
        os.environ[k] = "1"


def _execute(cell_fn, study: dict, cell_dir: str):
    """Runs in the worker: ('ok', summary, seconds) or ('error', one-line reason, traceback)."""
    _limit_threads()
    t0 = time.perf_counter()
    try:
        summary = cell_fn(study, cell_dir)
        return "ok", json.loads(canonical_json(summary)), time.perf_counter() - t0
    except Exception as exc:             # a failed cell must not stop the sweep
        return "error", f"{type(exc).__name__}: {exc}".splitlines()[0], traceback.format_exc()


# --- executors ------------------------------------------------------------------------------------

def _pool_context():
    # spawn, not fork: the parent may hold Dr.Jit / BLAS threads, and fork copies their locks
    return multiprocessing.get_context("spawn")


def _with_thread_env(fn):
    """Run fn with one BLAS thread in the environment children inherit."""
    saved = {k: os.environ.get(k) for k in THREAD_ENV}
    _limit_threads()
    try:
        return fn()
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _end_with_parent(parent: int) -> None:
    """Pool worker initializer: a thread that ends this worker once the sweep process that started it
    is gone (killed, even by SIGKILL: the worker is then re-parented), instead of running the cells
    already queued and then waiting for work forever."""
    def watch():
        while os.getppid() == parent:
            time.sleep(PARENT_CHECK_S)
        os._exit(1)

    threading.Thread(target=watch, name="end-with-parent", daemon=True).start()


def run_local(tasks, cell_fn, workers: int, on_done):
    """tasks: [(cell, cell_dir)]; calls on_done(cell, outcome) as cells finish."""
    if workers <= 1:
        for cell, d in tasks:
            on_done(cell, _execute(cell_fn, cell.study, str(d)))
        return
    def start():
        return cf.ProcessPoolExecutor(max_workers=workers, mp_context=_pool_context(),
                                      initializer=_end_with_parent, initargs=(os.getpid(),))
    pool = _with_thread_env(start)
    try:
        futs = {pool.submit(_execute, cell_fn, cell.study, str(d)): cell for cell, d in tasks}
        for fut in cf.as_completed(futs):
            on_done(futs[fut], _future_outcome(fut))
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()


def _future_outcome(fut):
    try:
        return fut.result()
    except Exception as exc:             # the worker process died (killed, out of memory)
        return "error", f"worker lost: {type(exc).__name__}: {exc}".splitlines()[0], ""


def run_dask(tasks, cell_fn, scheduler, on_done):
    """The same on a dask.distributed cluster at `scheduler` (an address, or a Client/cluster object)."""
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise SweepError("--scheduler needs dask[distributed] (pip install 'dask[distributed]')") from None
    own = not isinstance(scheduler, Client)
    try:
        client = Client(scheduler, timeout=30) if own else scheduler
    except (OSError, TimeoutError, ValueError) as exc:
        raise SweepError(f"--scheduler {scheduler}: cannot connect ({exc})") from None
    try:
        futs = {}
        for cell, d in tasks:
            f = client.submit(_execute, cell_fn, cell.study, str(d), key=f"hhcal-cell-{cell.id}", pure=False)
            futs[f] = cell
        for fut in as_completed(list(futs)):
            on_done(futs[fut], _future_outcome(fut))
    except BaseException:
        client.cancel(list(futs))
        raise
    finally:
        if own:
            client.close()


