"""The ``identify`` subcommand's arguments (registered by ``tdfh_rt.cli.main`` through COMMAND_MODULES).

Apart from ``tdfh_rt.design.identify`` so that building the parser (``tdfh-rt --help``, every command's
start-up) does not import numpy; the command itself is ``tdfh_rt.design.identify.cmd_identify``.
"""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("identify", help="identify J, B and k of eq. (10) from logged runs")
    p.add_argument("files", nargs="+", metavar="FILE.mcap", help="excitation runs (run --excitation)")
    p.add_argument("--mass", type=float, required=True, metavar="KG", help="m, measured on a scale")
    p.add_argument("--length", type=float, required=True, metavar="M",
                   help="L_cm, distance from the pitch axis to the centre of mass (balance point)")
    p.add_argument("--g", type=float, default=9.81, metavar="M/S2",
                   help="gravitational acceleration (default 9.81)")
    p.add_argument("--lag", type=float, default=0.0, metavar="S",
                   help="first-order rotor thrust lag to model (s; 0 = none)")
    p.add_argument("--esc-hold-ticks", type=int, default=0, metavar="N",
                   help="the ESC latches a new pulse every N ticks (20 at 50 Hz; 0 = none)")
    p.add_argument("--delay-ticks", type=int, default=0, metavar="N", help="ticks of input delay")
    p.add_argument("--config", metavar="FILE", help="the plant to validate next to the estimate "
                   "(default: the config logged with the first run)")
    p.add_argument("--strict", action="store_true", help="exit 1 (and write no --out) on any warning")
    p.add_argument("--out", metavar="FILE", help="write the [plant] section as TOML")
    p.add_argument("--json", action="store_true", help="the fit as one JSON document")
    p.set_defaults(func=_cmd_identify)


def _cmd_identify(args) -> int:
    from tdfh_rt.design.identify import cmd_identify
    return cmd_identify(args)
