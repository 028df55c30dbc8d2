"""MAVLink FTP (FILE_TRANSFER_PROTOCOL), refused at once: the vehicle has no file system.

Ground stations try FTP before the parameter protocol (MAVProxy opens
``@PARAM/param.pck``; QGC fetches component metadata). A vehicle that stays silent makes
them wait for their FTP timeout first; one that answers every request with a NAK (as PX4
does for a file it has not got) lets them fall back to ``PARAM_REQUEST_LIST`` at once.

Payload (mavlink.io/en/services/ftp.html): ``seq_number`` u16, ``session`` u8,
``opcode`` u8, ``size`` u8, ``req_opcode`` u8, ``burst_complete`` u8, padding u8,
``offset`` u32, ``data`` [239].
"""

from __future__ import annotations

import struct

from pymavlink.dialects.v20 import common as _M

PAYLOAD_LEN = 251
_HEADER = struct.Struct("<HBBBBBBI")

#: Requests about a path: there is none to find.
_PATH_OPCODES = frozenset({
    _M.MAV_FTP_OPCODE_LISTDIRECTORY, _M.MAV_FTP_OPCODE_OPENFILERO,
    _M.MAV_FTP_OPCODE_OPENFILEWO, _M.MAV_FTP_OPCODE_CREATEFILE,
    _M.MAV_FTP_OPCODE_REMOVEFILE, _M.MAV_FTP_OPCODE_CREATEDIRECTORY,
    _M.MAV_FTP_OPCODE_REMOVEDIRECTORY, _M.MAV_FTP_OPCODE_TRUNCATEFILE,
    _M.MAV_FTP_OPCODE_RENAME, _M.MAV_FTP_OPCODE_CALCFILECRC})
#: Requests within an open session: no session can have been opened.
_SESSION_OPCODES = frozenset({
    _M.MAV_FTP_OPCODE_READFILE, _M.MAV_FTP_OPCODE_BURSTREADFILE,
    _M.MAV_FTP_OPCODE_WRITEFILE})
#: Session housekeeping, harmless to acknowledge.
_ACKED_OPCODES = frozenset({_M.MAV_FTP_OPCODE_TERMINATESESSION,
                            _M.MAV_FTP_OPCODE_RESETSESSION})


def ftp_reply(payload: bytes | list[int]) -> bytes | None:
    """The reply payload to one FTP request: ACK for session housekeeping, NAK otherwise
    (``FileNotFound`` for a path, ``InvalidSession`` within a session, ``UnknownCommand``
    for anything else). ``None`` for a payload too short to carry a header, or a reply
    (ACK/NAK) someone else sent."""
    data = bytes(payload)
    if len(data) < _HEADER.size:
        return None
    seq, session, opcode, _, _, _, _, _ = _HEADER.unpack_from(data)
    if opcode in (_M.MAV_FTP_OPCODE_ACK, _M.MAV_FTP_OPCODE_NAK):
        return None
    if opcode in _ACKED_OPCODES:
        reply, body = _M.MAV_FTP_OPCODE_ACK, b""
    elif opcode in _PATH_OPCODES:
        reply, body = _M.MAV_FTP_OPCODE_NAK, bytes([_M.MAV_FTP_ERR_FILENOTFOUND])
    elif opcode in _SESSION_OPCODES:
        reply, body = _M.MAV_FTP_OPCODE_NAK, bytes([_M.MAV_FTP_ERR_INVALIDSESSION])
    else:
        reply, body = _M.MAV_FTP_OPCODE_NAK, bytes([_M.MAV_FTP_ERR_UNKNOWNCOMMAND])
    head = _HEADER.pack((seq + 1) & 0xFFFF, session, reply, len(body), opcode, 0, 0, 0)
    return (head + body).ljust(PAYLOAD_LEN, b"\0")
