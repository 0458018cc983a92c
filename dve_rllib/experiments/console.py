"""What a run prints and what it keeps quiet: `rllib: error/warning` lines, colour, log filters.

The messages of the experiment machinery go to stderr as one line each,
``rllib: error: ...`` or ``rllib: warning: ...``, as the `rllib` command
prints them. `plain_output` strips colour codes where nobody sees colour;
`quiet_logs` and `worker_setup_hook` drop log records that tell a user
nothing they can act on (`QUIET_LOGS`), in the driver and in Ray's workers.
"""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Callable, Sequence
from typing import Any

import colorama

#: Log records that tell a user of `rllib train` nothing they can act on:
#: (logger, start of the message). They come from the trial and env-runner
#: processes, so a worker setup hook installs the same filters there.
QUIET_LOGS = (
    # A new local instance turns token auth on, Ray's default; this one only
    # listens on 127.0.0.1 and goes away with the command.
    (
        "ray._private.authentication.authentication_token_setup",
        "Token authentication is enabled for this Ray cluster",
    ),
    # DVEPPO runs on the new API stack only; RLlib announces it per algorithm.
    ("ray.rllib.algorithms.algorithm_config", "You are running "),
    # RLlib's own RLModule.__init__ still builds the deprecated RLModuleConfig.
    ("ray._common.deprecation", "DeprecationWarning: `RLModule(config="),
    # Advice for Tune's Python API (reuse_actors), which the CLI does not expose.
    ("ray.tune.trainable.trainable", "Trainable.setup took"),
    ("ray.tune.utils.util", "Install gputil"),
)


def print_error(err: BaseException | str) -> None:
    """One ``rllib: error: ...`` line on stderr."""
    print(f"rllib: error: {err}", file=sys.stderr)


def print_warning(message: Warning | str) -> None:
    """One ``rllib: warning: ...`` line on stderr."""
    print(f"rllib: warning: {message}", file=sys.stderr)


def plain_output() -> None:
    """No ANSI colour codes on a stream that is not a terminal (or anywhere with NO_COLOR).

    Ray colours the '(pid=...)' prefix of worker output (RAY_COLOR_PREFIX=0
    turns that off) and a few words of its own messages (colorama's
    stripping wrapper removes those).
    """
    no_color = bool(os.environ.get("NO_COLOR"))
    for name in ("stdout", "stderr"):
        stream = getattr(sys, name)
        if isinstance(stream, colorama.ansitowin32.StreamWrapper):
            continue
        if no_color or not (hasattr(stream, "isatty") and stream.isatty()):
            os.environ["RAY_COLOR_PREFIX"] = "0"
            plain = colorama.AnsiToWin32(stream, strip=True, convert=False).stream
            setattr(sys, name, plain)
            _rebind_log_handlers(stream, plain)


def _rebind_log_handlers(old: Any, new: Any) -> None:
    """Points the logging handlers that write to `old` at `new`.

    Ray and Tune set up their handlers on import, holding the stream that
    `sys.stderr` was then: the colour of their messages about a failed
    trial would bypass the stripped stream otherwise.
    """
    loggers = [logging.getLogger(), *logging.Logger.manager.loggerDict.values()]
    for logger in loggers:
        for handler in getattr(logger, "handlers", ()):
            if isinstance(handler, logging.StreamHandler) and handler.stream is old:
                handler.setStream(new)


def quiet_logs(rules: Sequence[tuple[str, str]] = QUIET_LOGS) -> None:
    """Drops the log records of `rules` ((logger, message start) pairs) in this process."""
    for name, prefix in rules:
        logging.getLogger(name).addFilter(_drop_starting_with(prefix))


def _drop_starting_with(prefix: str) -> Callable[[logging.LogRecord], bool]:
    return lambda record: not record.getMessage().startswith(prefix)


def worker_setup_hook(rules: Sequence[tuple[str, str]] = QUIET_LOGS) -> Callable[[], None]:
    """A `worker_process_setup_hook` that installs the `rules` log filters in each Ray worker.

    A nested function, so that Ray pickles it by value: the workers of a
    joined cluster need not have dve_rllib installed to run it.
    """
    rules = tuple(rules)

    def quiet() -> None:
        import logging

        for name, prefix in rules:
            logging.getLogger(name).addFilter(
                lambda record, prefix=prefix: not record.getMessage().startswith(prefix)
            )

    return quiet
