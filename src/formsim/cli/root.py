"""The root ``formsim`` group, which imports a command's module only when it is asked for,
and :func:`main`, which maps errors to exit codes.

``formsim --help`` imports every command module (for the one-line help of each), so
command modules import their heavy dependencies (Optuna, Dask, matplotlib) inside the
command function; ``formsim run`` imports ``run.py`` alone. No command module imports
this one: the table below names them as strings.
"""

from __future__ import annotations

import importlib
import os
import sys
import warnings

import click

from ..backends.notice import compile_notice
from ..errors import FormsimError
from .options import (
    EXIT_INPUT,
    EXIT_INTERNAL,
    EXIT_INTERRUPTED,
    EXIT_OK,
    echo,
    say_compiling,
    show_warning,
)

COMMANDS = {
    "bench": "bench:bench",
    "compare": "compare:compare",
    "list": "list_cmd:list_",
    "reproduce": "reproduce:reproduce",
    "run": "run:run",
    "sensitivity": "sensitivity:sensitivity",
    "show": "show:show",
    "sweep": "sweep:sweep",
    "tune": "tune:tune",
    "validate": "validate:validate",
    "view": "view:view",
}
"""Command name -> ``module:attribute``, the module relative to this package."""


class LazyGroup(click.Group):
    """A :class:`click.Group` whose subcommands are imported on first use.

    Parameters
    ----------
    lazy_commands : dict of str to str
        Command name -> ``"module:attribute"``, the module relative to ``formsim.cli``.
    """

    def __init__(self, *args, lazy_commands: dict[str, str], **kwargs):
        super().__init__(*args, **kwargs)
        self.lazy_commands = dict(lazy_commands)

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted({*super().list_commands(ctx), *self.lazy_commands})

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        if cmd_name in self.lazy_commands and cmd_name not in self.commands:
            self.add_command(self._load(cmd_name), cmd_name)
        return super().get_command(ctx, cmd_name)

    def _load(self, cmd_name: str) -> click.Command:
        module_name, _, attr = self.lazy_commands[cmd_name].partition(":")
        module = importlib.import_module(f".{module_name}", __package__)
        command = getattr(module, attr)
        if not isinstance(command, click.Command):
            # a defect in the table above, not bad input: main() reports it as internal
            raise TypeError(
                f"formsim.cli.{module_name}.{attr} is a {type(command).__name__}, "
                "not a click command; fix COMMANDS in formsim/cli/root.py"
            )
        return command


@click.group(
    cls=LazyGroup,
    lazy_commands=COMMANDS,
    context_settings={"help_option_names": ["-h", "--help"]},
)
@click.version_option(package_name="formsim")
def cli():
    """formsim: formation control with obstacle avoidance (Wang & Li 2020), simulated exactly."""


def main(argv: list[str] | None = None) -> None:
    """Entry point: run the CLI, mapping errors to exit codes without tracebacks.

    Parameters
    ----------
    argv : list of str, optional
        The arguments after ``formsim``; default ``sys.argv[1:]``.
    """
    # Warnings read "warning: MESSAGE", one line, not Python's file:line and source
    # (restored on the way out, for callers that run main() in their own process).
    shown, warnings.showwarning = warnings.showwarning, show_warning
    try:
        # A first run that compiles the numba kernels says so, one line on stderr.
        with compile_notice(say_compiling):
            _main(argv)
    finally:
        warnings.showwarning = shown


def _main(argv: list[str] | None) -> None:
    try:
        cli.main(args=argv, prog_name="formsim", standalone_mode=False)
    except click.exceptions.Exit as exc:
        sys.exit(exc.exit_code)
    except click.UsageError as exc:
        echo(f"error: {exc.format_message()}", err=True)
        sys.exit(EXIT_INPUT)
    except click.Abort:
        echo("aborted", err=True)
        sys.exit(EXIT_INTERRUPTED)
    except FormsimError as exc:
        echo(f"error: {exc}", err=True)
        sys.exit(EXIT_INPUT)
    except SystemExit:
        raise
    except BrokenPipeError:
        sys.exit(EXIT_OK)
    except Exception as exc:  # noqa: BLE001 - the CLI never shows a traceback
        if os.environ.get("FORMSIM_DEBUG"):
            raise
        echo(
            f"internal error: {type(exc).__name__}: {exc} "
            "(set FORMSIM_DEBUG=1 for the traceback; please report)",
            err=True,
        )
        sys.exit(EXIT_INTERNAL)
