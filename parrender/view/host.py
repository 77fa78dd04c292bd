"""The engine behind the view: on its own thread, switched live in the background.

The engine is blocking (``render`` waits for the workers), so every call on it runs on one thread
(``parrender-engine``) and the event loop stays free. A new engine (another config, shading or
demo colours: all of them are fixed when workers start) starts on a second thread while the old
one keeps rendering; only when it is ready is it swapped in on the engine thread and the old one
closed there. A start that fails leaves the old engine serving and reports the error's one line.
An engine that stops by itself (a worker died, and the engine closed) is replaced on the engine
thread by a new one for the same choice before the next frame; the viewers hear it once (restarted,
or could not restart: then the next try waits ``RESTART_INTERVAL_S``), never once per input.

The host talks to an engine through ``render(camera[, jitter=])``, ``freeze_balance(frozen)``,
``last_timings`` and ``close()`` only, and builds engines through ``make_engine(config, model,
size, settings)``, so any engine-like object and factory fit.
"""

from __future__ import annotations

import asyncio
import dataclasses
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from parrender.knobs import SHADINGS
from parrender.text import printable


@dataclass(frozen=True)
class EngineChoice:
    """What an engine is started with: a shipped config's name, the shading, demo colours on/off."""

    config: str
    shading: str
    demo: bool


@dataclass(frozen=True)
class RenderedFrame:
    """One engine frame: the image ((H, W, 4) uint8, the host's own copy), its timings, its engine."""

    image: np.ndarray
    timings: object  # parallel.engine.FrameTimings (or an engine-like object's equivalent)
    choice: EngineChoice


def next_shading(shading: str) -> str:
    """The shading after ``shading`` in the ``r`` key's cycle (phong -> flat -> gouraud -> phong)."""
    return SHADINGS[(SHADINGS.index(shading) + 1) % len(SHADINGS)] if shading in SHADINGS else SHADINGS[0]


def one_line(exc: BaseException) -> str:
    """An exception as the one line the page shows (as the command line would print it)."""
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return printable(text, 300)


RESTART_INTERVAL_S = 5.0
"""After a failed restart, the next is tried on the first frame at least this many seconds later."""


class EngineDown(RuntimeError):
    """The engine stopped and no new one runs yet (the message says why)."""


def _engine_stopped(exc: BaseException) -> bool:
    """Whether ``exc`` from a frame means the engine itself stopped (a worker died: it closed itself)."""
    from parrender.parallel.supervisor import EngineError  # the view loads the engine's modules lazily

    return isinstance(exc, EngineError)


def _balances(engine) -> bool:
    """Whether ``engine`` moves shares or resolution between frames (only then is there anything to freeze)."""
    return getattr(engine, "equalizer", None) is not None or getattr(engine, "dfr", None) is not None


class EngineHost:
    """The serving engine, its thread, and the background start of the next one."""

    def __init__(
        self,
        model,
        size: tuple[int, int],
        settings,
        configs: dict,
        choice: EngineChoice,
        make_engine: Callable,
    ):
        """``configs``: shipped config name -> ``Config`` (what the menu offers); ``settings``: the
        ``RenderSettings`` every engine starts from (``choice`` sets its shading and colour mode)."""
        self.model = model
        self.size = size
        self.settings = settings
        self.configs = dict(configs)
        self.choice = choice
        self._make_engine = make_engine
        self._engine = None
        self._render_thread = ThreadPoolExecutor(1, thread_name_prefix="parrender-engine")
        self._start_thread = ThreadPoolExecutor(1, thread_name_prefix="parrender-engine-start")
        self._lock = threading.Lock()  # guards _starting and _closed against close() from another thread
        self._starting: EngineChoice | None = None
        self._alive: set = set()  # every engine constructed and not yet closed
        self._closed = False
        self.balance_frozen = False
        self._stopped: str | None = None  # why the serving engine stopped (None: it runs)
        self._next_restart = 0.0  # time.monotonic() before which no restart is tried
        self._loop: asyncio.AbstractEventLoop | None = None  # the loop the listeners live on
        self.restarts = 0  # engines restarted after they stopped
        self.listeners: list[Callable[[dict], None]] = []  # called on the event loop with status messages

    # -- engines -----------------------------------------------------------------------------------
    def _build(self, choice: EngineChoice):
        """Construct and start an engine for ``choice`` (runs on the start thread)."""
        config = self.configs[choice.config]
        settings = dataclasses.replace(
            self.settings,
            shading=choice.shading,
            color_mode="demo" if choice.demo else self.settings.color_mode,
        )
        engine = self._make_engine(config, self.model, self.size, settings)
        with self._lock:
            self._alive.add(engine)  # close() closes it whatever happens to the coroutine that wanted it
        try:
            engine.start()
            if self.balance_frozen and _balances(engine):
                engine.freeze_balance(True)
        except BaseException:
            self._retire(engine)
            raise
        return engine

    def _retire(self, engine) -> None:
        with self._lock:
            self._alive.discard(engine)
        engine.close()

    def start(self) -> None:
        """Start the first engine (blocking; its errors propagate to the command line)."""
        self._engine = self._start_thread.submit(self._build, self.choice).result()

    async def switch(self, choice: EngineChoice) -> None:
        """Start an engine for ``choice`` in the background and swap it in when it is ready; the
        listeners hear ``starting``, then ``switched`` or the error (the old engine keeps serving)."""
        with self._lock:
            if self._closed:
                return
            if self._starting is not None:
                self._notify(
                    {
                        "type": "error",
                        "text": f"{self._starting.config} is still starting; try again when it is up",
                    }
                )
                return
            self._starting = choice
        loop = asyncio.get_running_loop()
        self._notify(
            {
                "type": "status",
                "text": f"starting {choice.config} ({choice.shading}"
                f"{', demo colours' if choice.demo else ''}) ...",
            }
        )
        try:
            engine = await loop.run_in_executor(self._start_thread, self._build, choice)
        except Exception as exc:  # noqa: BLE001 - any failure keeps the old engine; the page shows why
            with self._lock:
                self._starting = None
            self._notify({"type": "error", "text": f"{choice.config}: {one_line(exc)}"})
            return
        try:
            await loop.run_in_executor(self._render_thread, self._swap, engine, choice)
        except RuntimeError:  # the host is closing (its threads refuse work): close() closes the engine
            return
        finally:
            with self._lock:
                self._starting = None
        self._notify({"type": "switched", "choice": dataclasses.asdict(choice)})

    def _swap(self, engine, choice: EngineChoice) -> None:
        """Put ``engine`` in service and close the old one (on the engine thread, between frames)."""
        old, self._engine, self.choice = self._engine, engine, choice
        self._stopped = None
        if old is not None:
            self._retire(old)

    @property
    def starting(self) -> EngineChoice | None:
        """The choice whose engine is starting in the background (None: none is)."""
        return self._starting

    # -- frames and balance ------------------------------------------------------------------------
    def _render(self, camera, jitter) -> RenderedFrame:
        if self._stopped is not None:
            self._revive()
        try:
            return self._render_once(camera, jitter)
        except Exception as exc:
            if not _engine_stopped(exc):
                raise
            self._stopped = one_line(exc)
            self._next_restart = 0.0  # the first restart at once
        self._revive()
        return self._render_once(camera, jitter)

    def _render_once(self, camera, jitter) -> RenderedFrame:
        engine = self._engine
        # copy=True: the frame stays valid after the next one starts
        image = engine.render(camera, jitter=jitter) if jitter != (0.0, 0.0) else engine.render(camera)
        return RenderedFrame(image, engine.last_timings, self.choice)

    def _revive(self) -> None:
        """The engine stopped (a worker died): start a new one for the same choice (on the engine
        thread, between frames), at most once per ``RESTART_INTERVAL_S``; ``EngineDown`` until one runs.
        The viewers hear once that it stopped and once that it runs again (or could not start)."""
        now = time.monotonic()
        if now < self._next_restart:
            raise EngineDown(f"the engine stopped ({self._stopped}); the next restart is in a few seconds")
        self._next_restart = now + RESTART_INTERVAL_S
        old, self._engine = self._engine, None
        if old is not None:
            self._retire(old)
        try:
            engine = self._build(self.choice)
        except Exception as exc:  # noqa: BLE001 - said once per attempt; the next frame after the interval retries
            text = (
                f"the engine stopped ({self._stopped}) and could not restart: {one_line(exc)}; "
                f"retrying every {RESTART_INTERVAL_S:g} s"
            )
            self._notify_from_thread({"type": "error", "text": text})
            raise EngineDown(text) from None
        self._engine = engine
        self.restarts += 1
        self._notify_from_thread(
            {"type": "status", "text": f"the engine stopped ({self._stopped}); restarted it"}
        )
        self._stopped = None

    def _notify_from_thread(self, message: dict) -> None:
        loop = self._loop
        if loop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(self._notify, message)

    async def render(self, camera, jitter=(0.0, 0.0)) -> RenderedFrame:
        """Render ``camera`` on the engine thread (frames of all sessions queue there, one at a time);
        ``jitter`` moves the sample points (idle anti-aliasing, ``render.accumulate.IdleAA``). An
        engine that stopped (a worker died) is restarted there first (``_revive``)."""
        self._loop = asyncio.get_running_loop()
        return await self._loop.run_in_executor(self._render_thread, self._render, camera, tuple(jitter))

    def _freeze(self, frozen: bool) -> None:
        self._engine.freeze_balance(frozen)  # raises for an engine that does not balance
        self.balance_frozen = frozen

    async def freeze_balance(self, frozen: bool) -> None:
        """Freeze (True) or unfreeze the serving engine's load balancing, and every later engine's."""
        await asyncio.get_running_loop().run_in_executor(self._render_thread, self._freeze, frozen)

    def _notify(self, message: dict) -> None:
        for listener in list(self.listeners):
            listener(message)

    # -- shutdown ----------------------------------------------------------------------------------
    def close(self) -> None:
        """Wait for the frame and the start in progress, then close every engine. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._start_thread.shutdown(wait=True, cancel_futures=True)
        self._render_thread.shutdown(wait=True, cancel_futures=True)
        with self._lock:
            engines, self._alive = list(self._alive), set()
        self._engine = None
        for engine in engines:
            engine.close()
