"""The ``parrender`` command line: the parser built from ``parrender.commands.COMMANDS``, and dispatch.

Every expected failure (bad PLY, bad config, no EGL, a worker dying) prints one line
``parrender: error: ...`` and exits 2; Ctrl-C exits 130, SIGTERM 143 (both after writing partial
results, each with one line on stderr). Set ``PARRENDER_DEBUG=1`` for tracebacks.
"""

from __future__ import annotations

import argparse
import os
import sys

from parrender.text import printable

DESCRIPTION = (
    "parrender: a parallel polygon renderer. PLY meshes go into a balanced kd-tree; frames are split "
    "across worker processes (sort-first tiles, sort-last kd-tree ranges, stereo, pixel and time "
    "decompositions) and composited."
)
HELP_WIDTH = 78
EPILOG = (
    "Run 'parrender COMMAND --help' for a command's options. A model goes before -c "
    "(parrender bench MODEL -c db-2). Shipped configs (-c NAME): {configs}. Shipped camera paths "
    "(--camera-path NAME): {paths}. PARRENDER_DEBUG=1 shows tracebacks."
)


def _wrapped(text: str) -> str:
    """``text`` filled to the help's width, never breaking a name at its hyphen (``cluster-db-2x2``)."""
    import textwrap

    return textwrap.fill(text, HELP_WIDTH, break_on_hyphens=False)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand of ``parrender.commands``; ``parrender --help``
    lists each command with its one-line summary (its ``help``)."""
    from parrender import __version__
    from parrender.commands import COMMANDS
    from parrender.commands.args import add_require_gpu_argument
    from parrender.config import shipped_config_dir, shipped_paths_dir

    epilog = EPILOG.format(
        configs=", ".join(sorted(p.stem for p in shipped_config_dir().glob("*.toml"))),
        paths=", ".join(sorted(p.stem for p in shipped_paths_dir().glob("*.path"))),
    )
    parser = argparse.ArgumentParser(
        prog="parrender",
        description=_wrapped(DESCRIPTION),
        epilog=_wrapped(epilog),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"parrender {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True, title="commands")
    for command in COMMANDS:
        command_parser = command.register(sub)
        if command.RENDERS:
            add_require_gpu_argument(command_parser)
        command_parser.set_defaults(func=command.run)
    return parser


def expected_errors() -> tuple[type[BaseException], ...]:
    """Exceptions that mean bad input or environment, reported in one line."""
    from parrender.config import ConfigError
    from parrender.mesh.cache import CacheError
    from parrender.mesh.ply import PlyError
    from parrender.parallel.engine import EngineError
    from parrender.render.camera import CameraPathError
    from parrender.render.context import ContextError
    from parrender.render.devices import DeviceError

    return (
        PlyError,
        ConfigError,
        CacheError,
        EngineError,
        CameraPathError,
        ContextError,
        DeviceError,
        FileNotFoundError,
        PermissionError,
        IsADirectoryError,
        ValueError,
    )


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Warnings as one line, ``parrender: warning: ...`` (no source line of parrender's own code)."""
    text = str(message).strip().splitlines()[0] if str(message).strip() else category.__name__
    print(f"parrender: warning: {printable(text)}", file=sys.stderr if file is None else file)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``parrender`` console script."""
    import warnings

    shown, warnings.showwarning = warnings.showwarning, _show_warning
    try:
        return _run(argv)
    finally:
        warnings.showwarning = shown


class _Termination:
    """SIGTERM (a job scheduler, ``timeout``, ``kill``) stops a run as Ctrl-C does, then exits 143.

    The handler raises ``KeyboardInterrupt``, so every command's interrupt path (stop the workers,
    release shared memory, write the partial results with ``complete: false``) runs unchanged;
    ``main`` then reports 143 instead of 130, and the one line on stderr says ``terminated``
    (``parrender.stopping``).
    """

    def __init__(self) -> None:
        self.received = False

    def __call__(self, signum, frame) -> None:
        from parrender import stopping

        self.received = True
        stopping.mark_terminated()
        raise KeyboardInterrupt

    def exit_code(self, code: int) -> int:
        from parrender import stopping

        if self.received and code == 130:
            stopping.report_stopped()  # unless the command reported the stop itself
            return 143
        return code


def _run(argv: list[str] | None) -> int:
    import signal
    import threading

    from parrender import stopping

    stopping.reset()
    termination = _Termination()
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, termination)
    try:
        return termination.exit_code(_run_command(argv))
    finally:
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, previous)


def _run_command(argv: list[str] | None) -> int:
    from parrender.commands.args import apply_require_gpu, models_given_as_configs

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        models_given_as_configs(args)
        apply_require_gpu(args)
        code = args.func(args)
        sys.stdout.flush()  # a closed pipe shows up here, not in the interpreter's exit
        return code
    except KeyboardInterrupt:
        from parrender.stopping import report_stopped

        report_stopped()
        return 130
    except BrokenPipeError:
        # the reader went away (``parrender info | head``): stop quietly, as cat does; point stdout
        # at /dev/null so the interpreter's final flush does not raise again
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
        return 141
    except Exception as exc:
        if os.environ.get("PARRENDER_DEBUG") or not isinstance(exc, expected_errors()):
            raise
        message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"parrender: error: {printable(message, 1000)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
