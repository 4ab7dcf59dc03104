"""CiA 301 and CiA 402 numbers that the master and the simulated drives both use.

This module owns the protocol constants only: COB-ID bases, NMT states and
commands, EMCY codes, SDO abort codes, the object indices and values that one
side writes and the other side reads, and the EDS both sides load.  It imports
nothing from this package, so every other module here may import it (the
simulator shares these numbers with the master without importing the master).
"""

from __future__ import annotations

from pathlib import Path

#: The object dictionary of one axis drive; the master (canopen.RemoteNode) and the
#: simulator (canopen.LocalNode) both load it.
EDS_PATH = Path(__file__).resolve().parent / "eds" / "athena_axis.eds"

# --------------------------------------------------------------------------- COB-IDs (CiA 301)
COB_NMT = 0x000
COB_SYNC = 0x080
COB_EMCY = 0x080                 # + node id
COB_TPDO1 = 0x180                # + node id
COB_RPDO1 = 0x200                # + node id
COB_TPDO2 = 0x280                # + node id
COB_RPDO2 = 0x300                # + node id
COB_SDO_REQUEST = 0x600          # + node id (client -> server)
COB_SDO_RESPONSE = 0x580         # + node id (server -> client)
COB_HEARTBEAT = 0x700            # + node id
COB_INVALID = 0x80000000         # bit 31 of a PDO COB-ID: PDO not valid
COB_NO_RTR = 0x40000000          # bit 30 of a TPDO COB-ID: no RTR allowed (the device decides)
COB_FRAME_29BIT = 0x20000000     # bit 29 of a COB-ID: 29-bit identifier
COB_SYNC_GENERATOR = 0x40000000  # bit 30 of 0x1005: this device generates SYNC
COB_ID_MASK = 0x7FF              # the 11-bit identifier of a COB-ID entry

#: SocketCAN error-frame class bit of bus-off (linux/can/error.h), which python-can passes on.
CAN_ERR_BUSOFF = 0x40

# --------------------------------------------------------------------------- NMT (CiA 301)
NMT_BOOT_UP = 0
NMT_STOPPED = 4
NMT_OPERATIONAL = 5
NMT_PRE_OPERATIONAL = 127
NMT_STATE_NAMES = {NMT_BOOT_UP: "BOOT-UP", NMT_STOPPED: "STOPPED", NMT_OPERATIONAL: "OPERATIONAL",
                   NMT_PRE_OPERATIONAL: "PRE-OPERATIONAL"}
NMT_START = 0x01                     # NMT command specifiers
NMT_STOP = 0x02
NMT_ENTER_PRE_OPERATIONAL = 0x80
NMT_RESET_NODE = 0x81
NMT_RESET_COMMUNICATION = 0x82
NMT_ALL_NODES = 0                    # node id 0 in an NMT command: every node

# --------------------------------------------------------------------------- EMCY (CiA 301 / 402)
EMCY_OVER_CURRENT = 0x2310       # continuous over-current (default of the ``emcy`` fault)
EMCY_PARAMETER = 0x6320          # parameter error
EMCY_HEARTBEAT = 0x8130          # life guard error or heartbeat error
EMCY_COMMUNICATION = 0x8100      # communication, generic (e.g. SYNC lost)
EMCY_PDO_LENGTH = 0x8210         # PDO not processed due to length error
EMCY_PDO_LENGTH_EXCEEDED = 0x8220  # PDO length exceeded
EMCY_FOLLOWING_ERROR = 0x8611    # CiA 402: following error
EMCY_POSITION_LIMIT = 0x8612     # CiA 402: reference limit
EMCY_NO_ERROR_MASK = 0xFF00      # codes 0x00xx: error reset / no error
ERROR_REGISTER_GENERIC = 0x01
ERROR_REGISTER_COMMUNICATION = 0x11  # generic (bit 0) + communication (bit 4)

# --------------------------------------------------------------------------- SDO abort codes
ABORT_TIMED_OUT = 0x05040000
ABORT_UNSUPPORTED_ACCESS = 0x06010000
ABORT_READ_ONLY = 0x06010002         # attempt to write a read-only object
ABORT_NO_OBJECT = 0x06020000         # object does not exist in the object dictionary
ABORT_WRITE_ONLY = 0x06010001        # attempt to read a write-only object
ABORT_NOT_MAPPABLE = 0x06040041
ABORT_PDO_LENGTH = 0x06040042        # the mapped objects would exceed the PDO length
ABORT_NO_SUBINDEX = 0x06090011       # sub-index does not exist
ABORT_VALUE_RANGE = 0x06090030
ABORT_CANNOT_STORE = 0x08000020
ABORT_DEVICE_STATE = 0x08000022      # data cannot be transferred because of the device state
#: What the SDO abort codes the master may meet mean (CiA 301, 7.2.4.3.17).
ABORT_MEANING = {
    ABORT_TIMED_OUT: "SDO protocol timed out",
    ABORT_UNSUPPORTED_ACCESS: "unsupported access to an object",
    0x06010001: "attempt to read a write-only object",
    ABORT_READ_ONLY: "attempt to write a read-only object",
    ABORT_NO_OBJECT: "object does not exist",
    ABORT_NOT_MAPPABLE: "object cannot be mapped to the PDO",
    0x06040042: "the mapped objects would exceed the PDO length",
    0x06040043: "general parameter incompatibility",
    0x06040047: "general internal incompatibility in the device",
    0x06070010: "data type does not match, length of service parameter does not match",
    ABORT_NO_SUBINDEX: "sub-index does not exist",
    ABORT_VALUE_RANGE: "invalid value for parameter",
    0x06090031: "value of parameter written too high",
    0x06090032: "value of parameter written too low",
    0x08000000: "general error",
    ABORT_CANNOT_STORE: "data cannot be transferred or stored",
    0x08000021: "data cannot be transferred or stored because of local control",
    ABORT_DEVICE_STATE: "data cannot be transferred or stored because of the present device state",
}

# --------------------------------------------------------------------------- object indices
OD_DEVICE_TYPE = 0x1000
OD_ERROR_REGISTER = 0x1001
OD_COB_ID_SYNC = 0x1005
OD_COB_ID_EMCY = 0x1014
OD_IDENTITY = 0x1018                 # :01 vendor id, :02 product code
IDENTITY_VENDOR_ID, IDENTITY_PRODUCT_CODE = 1, 2
OD_CONSUMER_HEARTBEAT = 0x1016       # :01 = producer node id << 16 | time in ms
OD_PRODUCER_HEARTBEAT = 0x1017       # ms
OD_RPDO_COMM = (0x1400, 0x1401)      # RPDO1, RPDO2 communication parameters
OD_TPDO_COMM = (0x1800, 0x1801)      # TPDO1, TPDO2 communication parameters
#: Every PDO communication parameter the master looks at: the four of the predefined
#: connection set per direction.  Those the configuration does not use are invalidated.
OD_RPDO_COMM_ALL = (0x1400, 0x1401, 0x1402, 0x1403)
OD_TPDO_COMM_ALL = (0x1800, 0x1801, 0x1802, 0x1803)
PDO_MAPPING_OFFSET = 0x200           # mapping parameter = communication parameter + 0x200
PDO_COB_ID, PDO_TRANSMISSION_TYPE = 1, 2   # sub-indices of a PDO communication parameter
PDO_INHIBIT_TIME, PDO_EVENT_TIMER = 3, 5   # TPDO: x 100 us, ms
OD_ABORT_CONNECTION_OPTION = 0x6007
OD_ERROR_CODE = 0x603F
OD_CONTROLWORD = 0x6040
OD_STATUSWORD = 0x6041
OD_QUICK_STOP_OPTION = 0x605A
OD_MODES_OF_OPERATION = 0x6060
OD_MODES_OF_OPERATION_DISPLAY = 0x6061
OD_POSITION_ACTUAL = 0x6064
OD_FOLLOWING_ERROR_WINDOW = 0x6065
OD_VELOCITY_ACTUAL = 0x606C
OD_TARGET_POSITION = 0x607A
OD_SOFTWARE_POSITION_LIMIT = 0x607D  # :01 min, :02 max
OD_QUICK_STOP_DECELERATION = 0x6085
OD_VELOCITY_OFFSET = 0x60B1
OD_INTERPOLATION_PERIOD = 0x60C2     # :01 value, :02 index (period = value x 10^index s)

#: Every object the start-up configuration may write (with every optional PDO on); the
#: ``sdo_refuse`` fault names one of them.
STARTUP_OBJECTS = frozenset(
    OD_RPDO_COMM_ALL + OD_TPDO_COMM_ALL
    + tuple(c + PDO_MAPPING_OFFSET for c in OD_RPDO_COMM + OD_TPDO_COMM)
    + (OD_COB_ID_SYNC, OD_COB_ID_EMCY, OD_MODES_OF_OPERATION, OD_INTERPOLATION_PERIOD,
       OD_FOLLOWING_ERROR_WINDOW, OD_QUICK_STOP_OPTION, OD_QUICK_STOP_DECELERATION,
       OD_SOFTWARE_POSITION_LIMIT, OD_ABORT_CONNECTION_OPTION, OD_CONSUMER_HEARTBEAT,
       OD_PRODUCER_HEARTBEAT))

# --------------------------------------------------------------------------- object values
DEVICE_TYPE_CIA402_SERVO = 0x00020192    # 0x1000: profile 402, additional information 2 (servo)
MODE_CSP = 8                             # 0x6060: cyclic synchronous position
QUICK_STOP_OPTION_HOLD = 6               # 0x605A: ramp down on 0x6085, stay in QUICK STOP ACTIVE
# 0x6007 abort connection option code (CiA 402): 0 no action, 1 fault signal, 2 disable
# voltage command, 3 quick stop command.  3: a drive that loses the master brakes on 0x6085
# and holds (0x605A = 6) instead of coasting (2) or leaving the stop to its fault reaction (1).
ABORT_CONNECTION_NO_ACTION = 0
ABORT_CONNECTION_FAULT = 1
ABORT_CONNECTION_DISABLE_VOLTAGE = 2
ABORT_CONNECTION_QUICK_STOP = 3
