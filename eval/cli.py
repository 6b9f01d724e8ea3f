"""The ``ctbench`` command: one typer app, each subcommand a few lines over a library function.

Subcommands live in ``eval/commands/<name>.py`` and each module exposes ``register(app)``.
This module turns the project's errors into one clear line and a non-zero exit; ``--debug``
shows the traceback instead.
"""

from __future__ import annotations

import importlib
import logging
import signal
import sys

import click
import typer

from robots.errors import CtbenchError


def _click_classes(name: str) -> tuple[type, ...]:
    """click's exception class ``name`` and, with a typer that runs its own copy of click (typer
    >= 0.20: its exceptions are not click's), that copy's, found among the bases of the public
    ``typer.BadParameter``."""
    return tuple({getattr(click.exceptions, name), *(c for c in typer.BadParameter.__mro__ if c.__name__ == name)})


_CLICK_ERRORS = _click_classes("ClickException")
_USAGE_ERRORS = _click_classes("UsageError")
_EXITS = tuple({click.exceptions.Exit, typer.Exit})
_ABORTS = tuple({click.exceptions.Abort, typer.Abort})

COMMANDS = ("simulate", "cloud", "calibrate", "distort", "correct", "evaluate", "run", "table", "sweep")

app = typer.Typer(
    name="ctbench",
    help="Benchmarks for continuous-time SLAM of 2D-profile laser scanners on robot arms.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)

_state = {"debug": False}


@app.callback()
def _main(
    debug: bool = typer.Option(False, "--debug", help="Show tracebacks instead of one-line errors."),
    verbose: bool = typer.Option(False, "--verbose", "-v", help="Log progress details."),
) -> None:
    _state["debug"] = debug
    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING,
        format="%(levelname)s: %(message)s",
    )


for _name in COMMANDS:  # a command whose module does not import is an error here, not a missing subcommand
    importlib.import_module(f"eval.commands.{_name}").register(app)


def _is_no_args_help(e: BaseException) -> bool:
    """Whether ``e`` is click's NoArgsIsHelpError (click >= 8.2, or typer's copy of it), told by its
    class name as typer itself does: neither exports the class."""
    return any(c.__name__ == "NoArgsIsHelpError" for c in type(e).__mro__)


def _is_scene_error(e: BaseException) -> bool:
    """Whether ``e`` is a :class:`scenes.SceneError`, told by its class, without importing
    ``scenes`` (and trimesh with it, 1.2 s) for the commands that never load a scene."""
    return any(c.__name__ == "SceneError" and c.__module__ == "scenes" for c in type(e).__mro__)


class Interrupted(BaseException):
    """SIGINT / SIGTERM inside a command: unwinds like KeyboardInterrupt (every ``except
    BaseException`` cleanup runs, e.g. :func:`slam.io.outdir.atomic_output_dir` removes its
    temporary folder) but is not one: CPython remembers a KeyboardInterrupt raised inside string
    ``exec`` code (dataclass creation during a lazy import) and kills the process with SIGINT at
    exit even though it was caught, and typer turns a KeyboardInterrupt into a silent return value."""

    def __init__(self, signum: int) -> None:
        super().__init__(f"signal {signum}")
        self.signum = signum


_signalled: list[int] = []


def _on_signal(signum, frame):
    _signalled.append(signum)
    raise Interrupted(signum)


def _usage_line(e) -> str:
    """One line for a click/typer usage error: the message with the option, and where to look."""
    msg = " ".join(e.format_message().split())
    ctx = getattr(e, "ctx", None)
    path = ctx.command_path if ctx is not None else "ctbench"
    return f"ctbench: error: {msg} (see '{path} --help')"


def _interrupted(signum: int | None) -> int:
    sig = signal.Signals(signum or signal.SIGINT)
    typer.echo(f"ctbench: interrupted ({sig.name}); partial outputs were removed, finished ones kept", err=True)
    return 128 + sig.value


def main(argv: list[str] | None = None) -> int:
    """Console entry point; returns the exit code.

    0 success; 1 a command reporting failures (e.g. failed sweep cells); 2 bad input (one line
    naming the file / topic / message / option, or a usage error); 3 an unexpected error (one
    line, ``--debug`` for the traceback); 130 / 143 interrupted by SIGINT / SIGTERM.
    """
    from eval.allocator import keep_freed_memory

    keep_freed_memory()  # freed arrays keep their pages: the same results, a fifth faster
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    for s, h in old.items():
        if h is not signal.SIG_IGN:  # a signal the parent ignores (a background job's SIGINT) stays ignored
            signal.signal(s, _on_signal)
    _signalled.clear()
    debug = "--debug" in (argv if argv is not None else sys.argv[1:])
    try:
        rv = app(args=argv, prog_name="ctbench", standalone_mode=False)
    except _EXITS as e:
        return int(getattr(e, "exit_code", 0) or 0)
    except _USAGE_ERRORS as e:
        if _is_no_args_help(e):  # bare `ctbench` / `ctbench CMD` without arguments: the help text
            e.show()
            return 2
        if debug:
            raise
        typer.echo(_usage_line(e), err=True)
        return 2
    except _CLICK_ERRORS as e:
        if debug:
            raise
        typer.echo(f"ctbench: error: {' '.join(e.format_message().split())}", err=True)
        return e.exit_code or 1
    except Interrupted as e:
        return _interrupted(e.signum)
    except (KeyboardInterrupt, *_ABORTS):  # raised by the code itself, not by our signal handler
        return _interrupted(_signalled[0] if _signalled else None)
    except Exception as e:  # ours (one line, exit 2) or unexpected (one line, exit 3); --debug: traceback
        if _signalled and not debug:
            # our signal arrived and library code wrapped the interrupt in its own exception
            # (pydantic does while a class is being built during an import): still interrupted
            return _interrupted(_signalled[0])
        if debug:
            raise
        if isinstance(e, CtbenchError) or _is_scene_error(e):
            typer.echo(f"ctbench: error: {e}", err=True)
            return 2
        typer.echo(f"ctbench: internal error: {type(e).__name__}: {e} (run with --debug for the traceback)", err=True)
        return 3
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    if rv == 130:  # typer turned a KeyboardInterrupt into the return value 130
        return _interrupted(_signalled[0] if _signalled else None)
    return rv if isinstance(rv, int) and not isinstance(rv, bool) else 0


if __name__ == "__main__":
    sys.exit(main())
