"""Running a sweep: the trials not yet in ``DIR/results.jsonl``, on local processes or on Dask.

Only this process writes the store; workers return records. Three ways to run, with the same
records (except timings and the worker's name), because a trial depends on its parameters only:

* ``workers == 1``: in this process, one trial after the other;
* ``workers > 1``: a ``concurrent.futures.ProcessPoolExecutor`` (spawned workers, BLAS limited to
  one thread each so that N workers use N cores; a worker ends itself when the sweep process
  dies, so a ``kill -9`` leaves no orphans). If a worker process dies (a crash in native
  code), the pool is restarted and the trials that were in flight are tried again; a trial in
  flight at two such deaths is recorded as failed;
* ``dask``: ``"local"`` starts a ``distributed.LocalCluster`` (``workers`` processes, one thread
  each); any other value is the address of a running scheduler (its workers must have this
  package installed and the logs at the same paths, or absolute ones). dask is imported only here.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from comparisons.errors import InputError
from comparisons.output import prepare_output
from comparisons.results import write_json

from .config import SweepConfig
from .progress import Progress
from .store import RESULTS, ResultStore, is_sweep_folder, scan_results
from .trial import job_of, run_trial

SWEEP_JSON = "sweep.json"
SINGLE_THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
MAX_WORKER_DEATHS = 2


@dataclass
class SweepOutcome:
    total: int
    skipped: int
    ran: int
    failed: int
    out: Path


def failed_record(job: dict[str, Any], message: str) -> dict[str, Any]:
    """The record of a trial that did not return one (its worker died or could not run it)."""
    p = job["params"]
    return {"trial_id": job["trial_id"], "status": "failed", "error": message,
            "label": job["label"], "line": job["line"], "estimator": p["estimator"],
            "particles": p.get("particles"), "seed": p["seed"], "grid": p["grid"],
            "diverged_ate": job["diverged_ate"], "params": p, "log": None, "metrics": None,
            "extras": None, "wall_s": None, "worker": None}


def _run_serial(jobs: list[dict[str, Any]]) -> Iterator[dict[str, Any]]:
    for job in jobs:
        yield run_trial(job)


def _exit_with_parent(parent: int) -> None:
    """Worker initializer: end this worker when the sweep process is gone (even by kill -9),
    instead of waiting forever for trials that will never come."""

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _spawn_pool(workers: int) -> cf.ProcessPoolExecutor:
    saved = {k: os.environ.get(k) for k in SINGLE_THREAD_ENV}
    try:
        for k in SINGLE_THREAD_ENV:  # inherited by the spawned workers (unless the user set it)
            os.environ.setdefault(k, "1")
        pool = cf.ProcessPoolExecutor(max_workers=workers,
                                      mp_context=multiprocessing.get_context("spawn"),
                                      initializer=_exit_with_parent, initargs=(os.getpid(),))
        # start every worker now, while the environment is set
        for f in [pool.submit(os.getpid) for _ in range(workers)]:
            f.result()
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return pool


def _run_pool(jobs: list[dict[str, Any]], workers: int) -> Iterator[dict[str, Any]]:
    queue = list(reversed(jobs))  # pop() from the end keeps the sweep's order
    deaths: dict[str, int] = {}
    pool = _spawn_pool(workers)
    in_flight: dict[cf.Future, dict[str, Any]] = {}
    try:
        while queue or in_flight:
            # at most two trials per worker in flight: a dead worker loses few, progress is fine
            while queue and len(in_flight) < 2 * workers:
                job = queue.pop()
                in_flight[pool.submit(run_trial, job)] = job
            finished, _ = cf.wait(in_flight, return_when=cf.FIRST_COMPLETED)
            broken = False
            for fut in finished:
                job = in_flight.pop(fut)
                try:
                    yield fut.result()
                except BrokenProcessPool:
                    broken = True
                    in_flight[fut] = job  # handled with the rest below
                except Exception as exc:  # e.g. a record that cannot be pickled back
                    yield failed_record(job, f"{type(exc).__name__}: {exc}")
            if broken:
                lost = list(in_flight.values())
                in_flight.clear()
                pool.shutdown(wait=False, cancel_futures=True)
                for job in lost:
                    deaths[job["trial_id"]] = deaths.get(job["trial_id"], 0) + 1
                    if deaths[job["trial_id"]] >= MAX_WORKER_DEATHS:
                        yield failed_record(job, "the worker process died while running this "
                                            f"trial ({MAX_WORKER_DEATHS} times)")
                    else:
                        queue.append(job)
                pool = _spawn_pool(workers)
    finally:
        for fut in in_flight:
            fut.cancel()
        pool.shutdown(wait=False, cancel_futures=True)


def _run_dask(jobs: list[dict[str, Any]], address: str, workers: int
              ) -> Iterator[dict[str, Any]]:
    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise InputError("--dask needs dask.distributed: pip install 'slam-compare[dask]'") from None
    cluster = None
    if address == "local":
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address=None)
        client = Client(cluster)
    else:
        try:
            client = Client(address, timeout=30)
        except OSError as exc:
            raise InputError(f"--dask {address}: cannot reach the scheduler ({exc})") from None
    try:
        by_key = {f"trial-{job['trial_id']}": job for job in jobs}
        futures = [client.submit(run_trial, job, key=key, pure=False)
                   for key, job in by_key.items()]
        for fut in as_completed(futures):
            job = by_key[fut.key]
            try:
                yield fut.result()
            except Exception as exc:  # the worker died (KilledWorker) or could not import us
                yield failed_record(job, f"{type(exc).__name__}: {exc}")
            fut.release()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _check_folder(out: Path, sweep: SweepConfig, trials: list[Any]) -> None:
    meta_path = out / SWEEP_JSON
    if meta_path.exists():
        import json

        try:
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
        except ValueError:
            meta = {}
        if meta.get("name") not in (None, sweep.name):
            raise InputError(f"{out}: holds results of sweep {meta.get('name')!r}, not "
                             f"{sweep.name!r}; choose another --out")
    # current_trials: the report shows these trials only, each under its label and line and
    # with its threshold as this file gives them, whatever else results.jsonl holds from
    # earlier versions of the sweep file (a label or a threshold is not part of a trial's id)
    current = {t.trial_id: {"label": t.label, "line": t.line, "diverged_ate": t.diverged_ate}
               for t in trials}
    write_json(meta_path, {"name": sweep.name, "source": sweep.source, "trials": len(trials),
                           "current_trials": dict(sorted(current.items())),
                           "seeds": list(sweep.seeds), "estimators": list(sweep.estimators),
                           "particles": list(sweep.particles), "oracle": sweep.oracle,
                           "logs": [{"label": lg.label, **lg.identity(), "grid": lg.grid,
                                     "seeds": list(lg.seeds), "estimators": list(lg.estimators),
                                     "diverged_ate": lg.diverged_ate} for lg in sweep.logs],
                           "compare": [list(pair) for pair in sweep.compare],
                           "run_config": sweep.run_config.to_dict()})


def run_sweep(sweep: SweepConfig, out: str | Path, *, workers: int | None = None,
              dask: str | None = None, stream: TextIO | None = None, tty: bool | None = None,
              on_record: Callable[[dict[str, Any]], None] | None = None,
              option: str = "--out") -> SweepOutcome:
    """Run every trial of ``sweep`` not yet recorded in ``out/results.jsonl``, appending each
    record as it arrives. Returns the counts; the report is built separately.

    ``out`` must be missing, an empty folder or a sweep's results folder (it holds
    ``results.jsonl``); anything else is an OutputError naming ``option``, before any trial."""
    out = Path(out)
    # Before any trial: a file, a foreign folder or an uncreatable path is refused (one line);
    # a sweep's own results folder is resumed in place.
    prepare_output(out, option, command="sweep", holds=is_sweep_folder,
                   holds_what=f"sweep results (no {RESULTS} file)")
    workers = workers or os.cpu_count() or 1
    if workers < 1:
        raise InputError(f"--workers must be at least 1, got {workers}")
    trials = sweep.trials()
    stream = stream if stream is not None else sys.stderr
    with ResultStore(out) as store:
        _check_folder(out, sweep, trials)
        scan = scan_results(out)
        warning = scan.warning(store.path)
        if warning is not None:
            print(f"sweep {sweep.name}: {warning}", file=stream, flush=True)
        recorded = {r["trial_id"]: r for r in scan.records}
        wanted = {t.trial_id for t in trials}
        pending = [t for t in trials if t.trial_id not in recorded]
        old = [r for tid, r in recorded.items() if tid in wanted]
        progress = Progress(len(trials), done=len(old),
                            failed=sum(r.get("status") != "ok" for r in old),
                            stream=stream, tty=tty)
        if old:
            print(f"sweep {sweep.name}: resuming, {len(old)} of {len(trials)} trials already "
                  f"in {store.path}", file=stream, flush=True)
        jobs = [job_of(t) for t in pending]
        if not jobs:
            records: Iterator[dict[str, Any]] = iter(())
        elif dask is not None:
            records = _run_dask(jobs, dask, workers)
        elif workers == 1 or len(jobs) == 1:
            records = _run_serial(jobs)
        else:
            records = _run_pool(jobs, min(workers, len(jobs)))
        ran = failed = 0
        try:
            for record in records:
                store.append(record)
                ran += 1
                failed += record.get("status") != "ok"
                progress.update(record)
                if on_record is not None:
                    on_record(record)
        finally:
            close = getattr(records, "close", None)
            if close is not None:
                close()
            progress.close()
    return SweepOutcome(total=len(trials), skipped=len(trials) - len(pending), ran=ran,
                        failed=failed, out=out)
