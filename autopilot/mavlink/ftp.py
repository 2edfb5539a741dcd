"""MAVLink FTP refusals: the autopilot has no file system, and says so at once.

Clients try MAVLink FTP whether or not AUTOPILOT_VERSION advertises
``MAV_PROTOCOL_CAPABILITY_FTP`` (MAVProxy's ``param fetch`` first asks for
``@PARAM/param.pck``; QGC reads component metadata). Without an answer each waits out its FTP
timeout before falling back to the ordinary protocol, so every request is answered here: session
resets and terminations with an ACK (there is nothing to reset), every other operation with a NAK
carrying the FTP error code, which makes the client fall back at once
[MAVLink devguide, FTP protocol; MAVProxy ``mavproxy_ftp.py``].

Pure: payload bytes in, payload bytes out.
"""

from __future__ import annotations

import struct

PAYLOAD_LEN = 251
"""FILE_TRANSFER_PROTOCOL.payload length."""

_HEADER = struct.Struct("<HBBBBBBI")  # seq, session, opcode, size, req_opcode, burst, pad, offset

OP_TERMINATE_SESSION = 1
OP_RESET_SESSIONS = 2
OP_READ_FILE = 5
OP_WRITE_FILE = 7
OP_BURST_READ_FILE = 15
OP_ACK = 128
OP_NAK = 129

ERR_INVALID_SESSION = 4
ERR_UNKNOWN_COMMAND = 7
ERR_FILE_NOT_FOUND = 10

_SESSION_OPS = frozenset({OP_READ_FILE, OP_WRITE_FILE, OP_BURST_READ_FILE})
# ListDirectory, OpenFileRO, CreateFile, RemoveFile, CreateDirectory, RemoveDirectory,
# OpenFileWO, TruncateFile, Rename, CalcFileCRC32: operations on a path, and no path exists.
_PATH_OPS = frozenset({3, 4, 6, 8, 9, 10, 11, 12, 13, 14})


def reply(payload: bytes | bytearray | list[int]) -> bytes | None:
    """The reply payload to one FTP request payload, or None for a reply (ACK/NAK) or garbage.

    Parameters
    ----------
    payload
        FILE_TRANSFER_PROTOCOL.payload as received (251 bytes; shorter is zero-padded, as a
        MAVLink 2 frame's trailing zeros are truncated on the wire).

    Returns
    -------
    bytes or None
        251 bytes: seq + 1, the request's session, ACK or NAK, the request opcode in
        req_opcode, and for a NAK size 1 with the error code in data[0].
    """
    raw = bytes(payload)[:PAYLOAD_LEN].ljust(_HEADER.size, b"\0")
    seq, session, opcode, _size, _req, _burst, _pad, _offset = _HEADER.unpack_from(raw)
    if opcode in (OP_ACK, OP_NAK):
        return None  # a reply, not a request: never answer one (two servers would ping-pong)
    if opcode in (OP_TERMINATE_SESSION, OP_RESET_SESSIONS):
        head = _HEADER.pack((seq + 1) & 0xFFFF, session, OP_ACK, 0, opcode, 0, 0, 0)
        return head.ljust(PAYLOAD_LEN, b"\0")
    if opcode in _SESSION_OPS:
        err = ERR_INVALID_SESSION
    elif opcode in _PATH_OPS:
        err = ERR_FILE_NOT_FOUND
    else:
        err = ERR_UNKNOWN_COMMAND
    head = _HEADER.pack((seq + 1) & 0xFFFF, session, OP_NAK, 1, opcode, 0, 0, 0)
    return (head + bytes([err])).ljust(PAYLOAD_LEN, b"\0")


__all__ = ["PAYLOAD_LEN", "reply"]
