"""The FastAPI app: routes, the embedded worker and the study reconciler."""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI

from racelab import __version__
from racelab.api import errors
from racelab.api.deps import StoreDep
from racelab.api.guard import Guard
from racelab.api.models import Health
from racelab.api.routes import reports, runs, studies
from racelab.api.settings import Settings
from racelab.runs import RunStore
from racelab.runs.executors import make_executor


class Background:
    """One thread: the embedded worker's polls and, every few seconds, telling Optuna the results of
    trials whose runs have finished (trials queued through the API have no search loop of their own).
    """

    def __init__(self, store: RunStore, settings: Settings, slots: int, poll_s: float = 1.0,
                 executor: dict[str, Any] | None = None) -> None:
        self.store = store
        self.worker = (make_executor(store, slots=slots, workspace=settings.workspace, **(executor or {}))
                       if slots > 0 else None)
        self.poll_s = poll_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True, name="racelab-background")

    def start(self) -> None:
        """Start the thread."""
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread and requeue the embedded worker's unfinished runs."""
        self._stop.set()
        self._thread.join(timeout=30)
        if self.worker is not None:
            self.worker.stop()
            self.worker.serve()  # hands unfinished runs back to the queue
            self.worker.close()

    def _loop(self) -> None:
        from racelab.search.runner import reconcile
        from racelab.search.study import available_studies, load_study

        last_reconcile = 0.0
        while not self._stop.is_set():
            try:
                if self.worker is not None:
                    self.worker.poll()
                if time.time() - last_reconcile > 3.0:
                    last_reconcile = time.time()
                    studies_with_runs = {r.study for r in self.store.list(limit=500)[0] if r.study}
                    for name in studies_with_runs & set(available_studies()):
                        reconcile(self.store, load_study(name)[0])
            except Exception as exc:  # keep serving; the error is in the log
                print(f"[background] {type(exc).__name__}: {exc}", flush=True)
            self._stop.wait(self.poll_s)


async def reap_forever(store: RunStore, settings: Settings) -> None:
    """Requeue (or fail) running runs whose worker stopped sending heartbeats, every
    `settings.reap_interval_s`: the server does it whether or not any worker runs.
    """
    while True:
        try:
            touched = await asyncio.to_thread(store.reap_stale, timeout_s=settings.stale_s)
            if touched:
                print(f"[reaper] runs without heartbeats for {settings.stale_s:.0f} s: {touched}", flush=True)
        except Exception as exc:  # keep serving; the error is in the log
            print(f"[reaper] {type(exc).__name__}: {exc}", flush=True)
        await asyncio.sleep(settings.reap_interval_s)


def create_app(settings: Settings | None = None, *, embedded_workers: int = 1,
               executor: dict[str, Any] | None = None) -> FastAPI:
    """Build the app. `embedded_workers`: slots of the worker inside the server (0: none); `executor`: its options
    (`racelab.runs.executors.make_executor`, e.g. {"executor": "ray", "address": …}; default the local one).
    """
    settings = settings or Settings()
    store = RunStore(settings.db_url)
    background = Background(store, settings, embedded_workers, executor=executor)

    @asynccontextmanager
    async def lifespan(_app: FastAPI):
        background.start()
        reaper = asyncio.create_task(reap_forever(store, settings))
        try:
            yield
        finally:
            reaper.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await reaper
            background.stop()

    app = FastAPI(
        title="racelab",
        version=__version__,
        description="Queue drone-racing training runs, follow them, read results, studies and reports. "
        "Requests that change state need `Authorization: Bearer <RACELAB_API_TOKEN>`; on a server bound "
        "beyond loopback, reads need it too (or RACELAB_API_READ_TOKEN). Bodies are limited in size and runs in "
        "cost; the queue has a quota (429). The limits are RACELAB_API_* environment variables (README).",
        lifespan=lifespan,
        default_response_class=errors.SafeJSONResponse,
    )
    app.state.settings = settings
    app.state.store = store
    app.include_router(runs.router)
    app.include_router(studies.router)
    app.include_router(reports.router)
    errors.install(app, settings)
    app.add_middleware(Guard, settings=settings)

    @app.get("/healthz", response_model=Health, tags=["health"], responses=errors.responses(400))
    def healthz(store: StoreDep) -> Health:
        """Liveness: the database answers."""
        store.list(limit=1)
        return Health(status="ok", database=store.engine.dialect.name, embedded_workers=embedded_workers,
                      version=__version__)

    return app
