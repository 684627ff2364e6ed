"""``tdfh-rt keygen FILE``: write the MAVLink signing key file from a passphrase read from the
terminal (twice) or as one line of standard input (``tdfh_rt.sidecar.signing``)."""

from __future__ import annotations

import getpass
import sys

from tdfh_rt.errors import EXIT_OK, UsageError
from tdfh_rt.sidecar.signing import MIN_PASSPHRASE, key_id, passphrase_to_key, write_key_file


def register(sub) -> None:
    k = sub.add_parser("keygen", help="write a MAVLink signing key file (0600) from a passphrase",
                       description="The key is the SHA-256 of the passphrase, as MAVProxy makes it: "
                       "sign from MAVProxy with 'signing key PASSPHRASE'. The passphrase is read from "
                       "the terminal (twice), or as one line from standard input.")
    k.add_argument("file", metavar="FILE", help="key file to write (telemetry.key_file)")
    k.add_argument("--force", action="store_true", help="replace an existing file")
    k.set_defaults(func=cmd_keygen)


def _read_passphrase() -> str:
    if sys.stdin is not None and sys.stdin.isatty():
        try:
            a = getpass.getpass("passphrase: ")
            b = getpass.getpass("again: ")
        except (EOFError, KeyboardInterrupt):
            raise UsageError("keygen: no passphrase given") from None
        if a != b:
            raise UsageError("keygen: the two passphrases differ")
        return a
    line = sys.stdin.readline() if sys.stdin is not None else ""
    return line.rstrip("\r\n")


def cmd_keygen(args) -> int:
    phrase = _read_passphrase()
    if len(phrase) < MIN_PASSPHRASE:
        raise UsageError(f"keygen: the passphrase needs at least {MIN_PASSPHRASE} characters")
    if any(c.isspace() for c in phrase):
        raise UsageError("keygen: the passphrase must have no spaces (MAVProxy takes it as one word)")
    key = passphrase_to_key(phrase)
    p = write_key_file(args.file, key, force=args.force)
    print(f"wrote {p} (mode 0600), key id {key_id(key)}; set telemetry.key_file to it, and in MAVProxy: "
          "signing key PASSPHRASE", file=sys.stderr)
    return EXIT_OK
