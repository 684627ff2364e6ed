"""The loop's inter-process channels: the per-tick record layout (``layout``), the shared-memory ring
that carries the records to the sidecar (``ring``) and the command mailbox back (``mailbox``);
docs/ipc.md. Standard library only. The package also offers the public names of the three, and the
modes and refusal reasons of ``tdfh_rt.states`` that the mailbox carries, so that one import serves a
module that needs all of them (``from tdfh_rt import ipc``).
"""

from tdfh_rt.ipc.layout import (FIELD_INDEX, FIELD_NAMES, FLAG_ESTOP, FLAG_HELD, FLAG_INVALID,  # noqa: F401
                                FLAG_NAMES, FLAG_NONFINITE, FLAG_OVERRUN, FLAG_SAT_PSI, FLAG_SAT_THETA,
                                FLAG_STALE, FLAG_WATCHDOG, LAYOUT_CRC, RECORD_FIELDS, RECORD_FORMAT,
                                RECORD_SIZE, RECORD_STRUCT, STATE_ACTIVE, STATE_ARMING, STATE_DISARMED,
                                STATE_FAILSAFE, TickRecord, as_dict, decode, flag_names)
from tdfh_rt.ipc.mailbox import (ACK_OK, ACK_REFUSED, ARM, COMMAND_NAMES, DISARM, MODE, NO_ACK,  # noqa: F401
                                 NO_ANSWER, SELECT, SET_GAIN, STOP, Mailbox)
from tdfh_rt.ipc.ring import (BLOCK_PREFIXES, DEFAULT_CAPACITY, RecordBatch, RecordRing,  # noqa: F401
                              RingError, SharedBlock, clean_stale_blocks)
from tdfh_rt.states import (MODE_HOLD, MODE_NAMES, MODE_SCENARIO, MODE_SETPOINT, REASON_NONE,  # noqa: F401
                            REFUSAL_REASONS, REFUSED_ARMED, REFUSED_BACKEND, REFUSED_BAD_GAIN,
                            REFUSED_BAD_MODE, REFUSED_BAD_SELECTION, REFUSED_BAD_SETPOINT,
                            REFUSED_EXPIRED, REFUSED_FAILSAFE_LATCHED, REFUSED_GAIN_DESIGN,
                            REFUSED_GAIN_UNSTABLE, REFUSED_GAIN_VALUE, REFUSED_MCU_RESET,
                            REFUSED_NOT_ACTIVE, REFUSED_NOT_DISARMED, REFUSED_NOT_READY,
                            REFUSED_SHUTTING_DOWN,
                            REFUSED_SYSTEMD_ARM, REFUSED_UNKNOWN_COMMAND, STATE_NAMES, refusal_text)
