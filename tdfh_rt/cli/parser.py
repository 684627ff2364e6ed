"""The argument parser of every command (``tdfh-rt`` and ``python -m hil``) and the one place that
turns a failure into a message and an exit code (the codes: ``tdfh_rt.errors``)."""

from __future__ import annotations

import argparse
import os
import sys

from tdfh_rt.errors import EXIT_INTERNAL, EXIT_INTERRUPTED, EXIT_OK, EXIT_USAGE, TdfhError, UsageError


class Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are a ``UsageError`` (exit 2, one line, no usage dump)."""

    #: the program name of the whole command line (``tdfh-rt``), set on its subparsers too
    root_prog: str | None = None

    def error(self, message: str):
        root = self.root_prog or self.prog
        where = self.prog[len(root):].strip() if self.prog.startswith(root) else self.prog
        raise UsageError(message, where=where or None)

    def add_subparsers(self, **kwargs):
        action = super().add_subparsers(**kwargs)
        root = self.root_prog or self.prog
        make = action.add_parser

        def add_parser(name, **kw):        # every subparser knows the root program's name
            sub = make(name, **kw)
            if isinstance(sub, Parser):
                sub.root_prog = root
            return sub
        action.add_parser = add_parser
        return action


#: import names whose package is installed under another name
_PACKAGES = {"can": "python-can", "serial": "pyserial", "foxglove": "foxglove-sdk",
             "dask": "dask[distributed]"}
_OURS = ("tdfh_rt", "hil", "firmware_bridge")


def missing_package(e: ModuleNotFoundError) -> str | None:
    """The message for a third-party package this interpreter lacks (a command run with another
    Python than the one tdfh-rt was installed into, or an install without its dependencies); None
    when the missing module is one of this project's own (a broken install: an internal error)."""
    top = (e.name or "").split(".")[0]
    if not top or top in _OURS:
        return None
    return (f"the Python package '{_PACKAGES.get(top, top)}' is not installed for {sys.executable}: "
            "run tdfh-rt from the environment it was installed into, or install it there "
            "(pip install -e . in the repository)")


def run_parser(parser: argparse.ArgumentParser, argv: list[str] | None = None) -> int:
    """Parse, dispatch to ``args.func``, and turn every failure into a message and an exit code:
    a ``TdfhError`` its own (bad input 2), interrupted 130, an internal error 1 (a traceback only
    with TDFH_DEBUG=1)."""
    prog = parser.prog
    try:
        args = parser.parse_args(argv)
        if not getattr(args, "func", None):
            parser.print_help(sys.stderr)
            return EXIT_USAGE
        return args.func(args)
    except TdfhError as e:
        for line in e.lines():
            print(f"{prog}: error: {line}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        return EXIT_OK
    except ModuleNotFoundError as e:
        line = missing_package(e)
        if line is None or os.environ.get("TDFH_DEBUG"):
            raise
        print(f"{prog}: error: {line}", file=sys.stderr)
        return EXIT_USAGE
    except Exception as e:  # an internal error, not bad input: short message, traceback on request
        if os.environ.get("TDFH_DEBUG"):
            raise
        print(f"{prog}: internal error: {type(e).__name__}: {e} (set TDFH_DEBUG=1 for a traceback)",
              file=sys.stderr)
        return EXIT_INTERNAL
