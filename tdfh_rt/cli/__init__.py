"""The ``tdfh-rt`` command line (``tdfh_rt.cli.main``); ``entry`` is the program."""

import sys

from tdfh_rt.sidecar.launch import prelaunch_for


def entry() -> None:
    """The ``tdfh-rt`` program (and ``python -m tdfh_rt``). The sidecar's interpreter of a
    ``tdfh-rt run`` is started first, before even the command line's modules are imported
    (docs/daemon.md, "Start-up"); then ``tdfh_rt.cli.main.entry``."""
    prelaunch_for(sys.argv[1:])
    from tdfh_rt.cli.main import entry as main_entry  # lazy: after the sidecar's interpreter started
    main_entry()
