"""``tdfh-rt service render`` and ``python -m tdfh_rt.service render``: print or write the systemd
unit with the installed ``ExecStart=`` program (``tdfh_rt.service``; docs/service.md)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

from tdfh_rt.cli.parser import Parser, run_parser
from tdfh_rt.errors import EXIT_OK, SetupError
from tdfh_rt.fileio import previous_note, writable_file, write_output
from tdfh_rt.service import UNIT_NAME, default_exec, default_template, render_unit


def cmd_render(args) -> int:
    if args.output and args.output != "-":
        writable_file(args.output, "--output")
    exec_path = args.exec_path or default_exec()
    if not exec_path:
        raise SetupError("no installed tdfh-rt script found; pass --exec PATH", where="--exec")
    tpl = Path(args.template) if args.template else default_template()
    try:
        template = tpl.read_text()
    except OSError as e:
        raise SetupError(f"cannot read the template '{tpl}': {e.strerror} (pass --template FILE)",
                         where="--template") from None
    text = render_unit(exec_path, template)
    # a unit whose ExecStart= program is missing is refused by systemd at its start: refused here,
    # before anything is written
    if not (os.path.isfile(exec_path) and os.access(exec_path, os.X_OK)):
        raise SetupError(f"'{exec_path}' is not an executable file, and systemd would refuse the unit "
                         "(install tdfh-rt there first, or pass the installed script)", where="--exec")
    if args.output and args.output != "-":
        try:
            bak = write_output(args.output, text)
        except OSError as e:
            raise SetupError(f"cannot write '{args.output}': {e.strerror}", where="--output") from None
        print(f"wrote {args.output} (ExecStart program {exec_path}){previous_note([bak])}",
              file=sys.stderr)
    else:
        sys.stdout.write(text)
    return EXIT_OK


def _add_render(sub) -> None:
    r = sub.add_parser("render", help="print the unit with the installed ExecStart path")
    r.add_argument("--exec", dest="exec_path", metavar="PATH",
                   help="the tdfh-rt program for ExecStart= (default: the installed script)")
    r.add_argument("--template", metavar="FILE", help=f"the unit template (default: {UNIT_NAME} "
                   "of the source tree)")
    r.add_argument("-o", "--output", metavar="FILE", help="write here instead of stdout")
    r.set_defaults(func=cmd_render)


def register(subparsers) -> None:
    """Add ``service render`` to the ``tdfh-rt`` command line."""
    s = subparsers.add_parser("service", help="the systemd unit: render it for this install")
    _add_render(s.add_subparsers(dest="service_command", metavar="ACTION", required=True))


def main(argv: list[str] | None = None) -> int:
    """``python -m tdfh_rt.service render ...``."""
    p = Parser(prog="python -m tdfh_rt.service", description="Render the systemd unit of tdfh-rt.")
    _add_render(p.add_subparsers(dest="command", metavar="ACTION", required=True, parser_class=Parser))
    return run_parser(p, argv)
