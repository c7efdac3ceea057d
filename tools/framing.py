"""Line framing of the lamp's serial protocol (docs/protocol.md §2), in one place.

Every line, both directions, is ``$BODY*CCCC\\n``: ``CCCC`` is the CRC-16/XMODEM
(poly 0x1021, init 0 = ``binascii.crc_hqx(body, 0)``) of the bytes of ``BODY`` as four
uppercase hex digits; ``BODY`` is printable ASCII without ``$`` and ``*``.  A request is
at most 40 bytes before the ``\\n``.

Used by tools/provision.py, the tests and hil_sim; only the standard library.

    >>> frame("GETID")
    b'$GETID*997F\\n'
    >>> parse_line(b"$ID,42*319E\\r\\n")
    'ID,42'
"""
from __future__ import annotations

import binascii

MAX_REQUEST_BYTES = 40          # before the "\n"; the firmware answers ERR,TOOLONG beyond


class FrameError(ValueError):
    """A line that is not ``$BODY*CCCC`` (the firmware's ERR,FRAMING)."""


class ChecksumError(FrameError):
    """A well-formed line whose CRC does not match its body (the firmware's ERR,CHECKSUM)."""

    def __init__(self, msg: str, body: str, got: int, want: int):
        super().__init__(msg)
        self.body, self.got, self.want = body, got, want


def crc16(body: bytes) -> int:
    """CRC-16/XMODEM of ``body``: 0x31C3 for b"123456789"."""
    return binascii.crc_hqx(body, 0)


def _check_body(body: bytes) -> None:
    for b in body:
        if not 0x20 <= b <= 0x7E or b in b"$*":
            raise FrameError(f"body byte 0x{b:02X} is not printable ASCII other than '$' and '*': "
                             f"{body!r}")


def frame(body: str | bytes) -> bytes:
    """The framed line ``$BODY*CCCC\\n`` for ``body``."""
    raw = body.encode("ascii") if isinstance(body, str) else bytes(body)
    _check_body(raw)
    return b"$" + raw + b"*" + b"%04X" % crc16(raw) + b"\n"


def parse_line(line: bytes) -> str:
    """The body of a framed line (trailing ``\\r``/``\\n`` ignored).

    Raises FrameError if the line is not ``$BODY*CCCC`` with four hex digits, and
    ChecksumError (a FrameError) if the CRC does not match.
    """
    line = bytes(line).rstrip(b"\r\n")
    if not line.startswith(b"$"):
        raise FrameError(f"no leading '$': {line!r}")
    star = line.rfind(b"*")
    if star < 0:
        raise FrameError(f"no '*' before the CRC: {line!r}")
    body, crc_text = line[1:star], line[star + 1:]
    if len(crc_text) != 4 or any(c not in b"0123456789ABCDEF" for c in crc_text):
        raise FrameError(f"CRC {crc_text!r} is not 4 uppercase hex digits: {line!r}")
    _check_body(body)
    got, want = int(crc_text, 16), crc16(body)
    text = body.decode("ascii")
    if got != want:
        raise ChecksumError(f"CRC {got:04X} does not match body {text!r} (CRC {want:04X})",
                            text, got, want)
    return text


class FieldError(ValueError):
    """A well-framed body whose fields make no sense (a key given twice); not a FrameError:
    the line arrived intact, so sending the request again would get the same answer."""


def parse_fields(body: str) -> tuple[str, list[str], dict[str, str]]:
    """Split a body into (kind, positional fields, key=value fields).

    ``"INFO,fw=1.0.0,proto=1,id=7"`` -> ``("INFO", [], {"fw": "1.0.0", "proto": "1", "id": "7"})``;
    ``"OK,SETID,7"`` -> ``("OK", ["SETID", "7"], {})``.  A key given twice raises FieldError
    naming it: ``id=5,id=7`` has no one meaning, and keeping either would be a guess.
    """
    kind, *rest = body.split(",")
    positional = [f for f in rest if "=" not in f]
    keyed: dict[str, str] = {}
    for key, value in (f.split("=", 1) for f in rest if "=" in f):
        if key in keyed:
            raise FieldError(f"the field {key!r} appears twice ({key}={keyed[key]}, {key}={value}): {body!r}")
        keyed[key] = value
    return kind, positional, keyed
