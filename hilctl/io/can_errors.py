"""What a CAN error frame says (linux/can/error.h): SocketCAN reports the controller's
trouble as error frames, whose ID holds the error's class and whose data the details. The
loop stops on any of them; this names the reason, so that "bus-off" and "error passive"
read as such in the stop reason, the event log and the report."""

from __future__ import annotations

import can

#: Classes in an error frame's ID (CAN_ERR_*), the ones a drive's bus gives.
CAN_ERR_TX_TIMEOUT = 0x00000001
CAN_ERR_LOSTARB = 0x00000002
CAN_ERR_CRTL = 0x00000004
CAN_ERR_PROT = 0x00000008
CAN_ERR_TRX = 0x00000010
CAN_ERR_ACK = 0x00000020
CAN_ERR_BUSOFF = 0x00000040
CAN_ERR_BUSERROR = 0x00000080
CAN_ERR_RESTARTED = 0x00000100
#: The controller's state in data[1] of a CAN_ERR_CRTL frame.
CAN_ERR_CRTL_RX_WARNING, CAN_ERR_CRTL_TX_WARNING = 0x04, 0x08
CAN_ERR_CRTL_RX_PASSIVE, CAN_ERR_CRTL_TX_PASSIVE = 0x10, 0x20

_CLASSES = (
    (CAN_ERR_BUSOFF, "bus-off"),
    (CAN_ERR_TX_TIMEOUT, "transmit timeout"),
    (CAN_ERR_ACK, "no acknowledge"),
    (CAN_ERR_TRX, "transceiver error"),
    (CAN_ERR_PROT, "protocol violation"),
    (CAN_ERR_BUSERROR, "bus error"),
    (CAN_ERR_LOSTARB, "lost arbitration"),
    (CAN_ERR_RESTARTED, "controller restarted"),
)


def describe(frame: can.Message) -> str:
    """The error frame's trouble in a few words: the gravest class it carries first."""
    cls = frame.arbitration_id
    if cls & CAN_ERR_CRTL:
        state = frame.data[1] if len(frame.data) > 1 else 0
        if state & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE):
            return "bus-off" if cls & CAN_ERR_BUSOFF else "error passive"
        if state & (CAN_ERR_CRTL_RX_WARNING | CAN_ERR_CRTL_TX_WARNING):
            return "bus-off" if cls & CAN_ERR_BUSOFF else "error warning"
    for bit, words in _CLASSES:
        if cls & bit:
            return words
    return f"class 0x{cls:08x}"
