"""The ``servotune`` command: parse, call the library, print or write. Nothing else.

Each capability registers its sub-command from ``servotune.commands.<name>``; a user
error (bad flag, missing file, malformed JSON, invalid value) prints one line and exits 2.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
import warnings

from servotune import __version__

#: sub-command modules, in the order ``--help`` lists them
COMMANDS = ("identify", "model", "tune", "robust", "rig", "hil", "workbench", "study",
            "reproduce",
            "docs")

#: exceptions that mean "the user asked for something wrong", not a bug
USER_ERRORS = (ValueError, TypeError, FileNotFoundError, IsADirectoryError, PermissionError,
               NotADirectoryError, FileExistsError, json.JSONDecodeError, KeyError)


class UsageError(Exception):
    """Raised by the parser instead of printing usage and exiting."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, no usage dump
        raise UsageError(f"{self.prog}: {message}")


def _option_help_with_default(action: argparse.Action) -> str | None:
    """The option's help text, ending with its default when the text does not name one."""
    text = action.help or ""
    if (not action.option_strings or action.required or action.nargs == 0
            or text == argparse.SUPPRESS or "default" in text.lower()):
        return action.help
    value = "none" if action.default is None else str(action.default).replace("%", "%%")
    return f"{text} (default: {value})".lstrip()


def _show_defaults(parser: argparse.ArgumentParser) -> None:
    # every option's help says its default, also for options whose author forgot to
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in dict.fromkeys(action.choices.values()):
                _show_defaults(child)
        else:
            action.help = _option_help_with_default(action)


def build_parser() -> argparse.ArgumentParser:
    """The ``servotune`` argument parser with every installed sub-command.

    Returns
    -------
    argparse.ArgumentParser
        The parser :func:`main` uses; the CLI reference of the manual is generated from it.
    """
    parser = _Parser(
        prog="servotune",
        description="Identify, tune, verify and run servo controllers: from recorded rig "
                    "data to a model, a tuned and verified controller and a hardware-in-the-"
                    "loop run.",
        epilog="Documentation: 'servotune docs' prints the path of the HTML manual "
               "('servotune docs --open' opens it); 'servotune COMMAND --help' describes "
               "one command.",
    )
    parser.add_argument("--version", action="version", version=f"servotune {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"servotune.commands.{name}")
        except ModuleNotFoundError as e:  # a capability not installed in this build
            if e.name != f"servotune.commands.{name}":
                raise
            continue
        module.register(sub)
    _show_defaults(parser)
    return parser


def _one_line_warning(message, category, filename, lineno, file=None, line=None) -> None:
    # a warning on the command line is one line too, without the source line under it
    print(f"servotune: warning: {message}", file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    """Run the ``servotune`` command.

    Parameters
    ----------
    argv : list of str, optional
        The arguments after the program name; default ``sys.argv[1:]``.

    Returns
    -------
    int
        The exit code: 0 success, 2 a user error (one line on stderr), 130 interrupted,
        otherwise the sub-command's own code.
    """
    with warnings.catch_warnings():
        warnings.showwarning = _one_line_warning
        return _main(argv)


def _main(argv: list[str] | None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if not getattr(args, "func", None):
            parser.print_help()
            return 2
        rc = args.func(args)
        return int(rc or 0)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except USER_ERRORS as e:
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        if isinstance(e, KeyError):
            msg = f"missing key {e}"
        print(f"servotune: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("servotune: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # the reader went away (``servotune ... | head``): not an error worth a traceback;
        # point stdout at /dev/null so the interpreter's final flush does not raise again
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    sys.exit(main())
