"""Stop signals of a training process: SIGINT and SIGTERM request a stop that the loop honours
at its next safe point (:class:`StopSignals`); the loop then raises :class:`Interrupted`."""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading


class Interrupted(KeyboardInterrupt):
    """`Trainer.run` stopped on a signal after writing a checkpoint; `exit_code` = 128 + signal."""

    def __init__(self, signum: int, message: str):
        super().__init__(message)
        self.signum, self.exit_code = signum, 128 + signum

    @classmethod
    def at_checkpoint(cls, signum: int, step: int, run_dir) -> "Interrupted":
        """The stop of the run in `run_dir` at `step`, checkpointed: prints how to continue it."""
        message = (f"{signal.Signals(signum).name} at step {step}: checkpoint written; continue "
                   f"with python -m experiments.run --resume {run_dir}")
        print("\n" + message, flush=True)
        return cls(signum, message)


class StopSignals:
    """SIGINT and SIGTERM of a training process, from start-up to exit (main thread only).

    While a loop accepts stop requests (``on_request`` given), the first signal sets ``requested``
    and calls ``on_request(signum)`` (the loop honours it at its next safe point) and a second one
    exits at once; otherwise (start-up, restore) the first one exits at once. Exiting at once
    prints one line naming the signal and ends the process with 128 + signal, even while the main
    thread is inside a compilation: a thread counts the deliveries from ``signal.set_wakeup_fd``'s
    pipe, because Python runs a handler once for all the deliveries of one native call. The run's
    config, summaries and checkpoints are written by renaming, so none is left half-written.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, on_request=None, stage: str = "during start-up, before the first step"):
        self.on_request, self.stage = on_request, stage    # on_request(signum): a loop accepts
        self.requested: int | None = None
        self._deliveries = 0

    def __enter__(self) -> StopSignals:
        read_fd, self._write_fd = os.pipe()
        os.set_blocking(self._write_fd, False)        # set_wakeup_fd's requirement
        self._previous = {signum: signal.signal(signum, self._handle) for signum in self.SIGNALS}
        self._previous_fd = signal.set_wakeup_fd(self._write_fd, warn_on_full_buffer=False)
        threading.Thread(target=self._count, args=(read_fd,), daemon=True, name="stop-signals").start()
        return self

    def __exit__(self, *exc_info) -> None:
        signal.set_wakeup_fd(self._previous_fd)
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        os.close(self._write_fd)                      # the counting thread reads EOF and ends

    def _handle(self, signum, frame) -> None:
        """The Python-level handler (main thread, between bytecodes): a stop request."""
        if self.on_request is not None and self.requested is None:
            self.requested = signum
            self.on_request(signum)

    def _count(self, read_fd: int) -> None:
        """Every delivery, as the C-level handler writes it to the wakeup pipe."""
        with os.fdopen(read_fd, "rb", buffering=0) as pipe:
            while data := pipe.read(64):
                for signum in data:
                    if signum not in self.SIGNALS:
                        continue
                    self._deliveries += 1
                    if self.on_request is None or self._deliveries > 1:
                        name, code = signal.Signals(signum).name, 128 + signum
                        line = f"\n{name} {self.stage}: exiting at once with {code}\n"
                        os.write(sys.stderr.fileno(), line.encode())    # takes no lock
                        os._exit(code)


class StopRequested(Exception):
    """Raised by :meth:`StopRequest.check` at a safe point once a stop signal arrived."""


class StopRequest:
    """The loop's side of a stop signal: :meth:`request` (the ``on_request`` of
    :func:`stop_requests`) records the signal and says on stderr what happens next;
    :meth:`check`, called at each safe point, then raises :class:`StopRequested`.
    ``saved_step()`` names the latest checkpoint, what a second signal would fall back to."""

    def __init__(self, saved_step):
        self.saved_step = saved_step
        self.signum: int | None = None

    def request(self, signum: int) -> None:
        self.signum = signum
        print(f"\n{signal.Signals(signum).name}: stopping at the next safe point to write a "
              f"checkpoint (send it again to exit at once, losing the steps since step "
              f"{self.saved_step() or 0})", file=sys.stderr, flush=True)

    def check(self) -> None:
        if self.signum is not None:
            raise StopRequested


@contextlib.contextmanager
def stop_requests(on_request):
    """While a loop runs and writes its last checkpoint, SIGINT and SIGTERM call
    ``on_request(signum)`` (the loop stops at its next safe point); a second signal exits at once
    (128 + signal, no checkpoint: :class:`StopSignals`). Main thread only: elsewhere, nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    with StopSignals(on_request, stage="again"):
        yield
