"""A minimal client of the lamp's serial protocol (docs/protocol.md §2), for the harness's
own tests and tools.  Provisioning proper is tools/provision.py; this module exists so the
simulator can be checked without depending on it.

The line framing (``$BODY*CCCC``, CRC-16/XMODEM) is tools/framing.py's, shared with the
provisioning tool.
"""
from __future__ import annotations

import time

import serial

from tools.framing import FieldError
from tools.framing import FrameError as ProtocolError  # noqa: F401  (re-exported for tests)
from tools.framing import frame  # noqa: F401
from tools.framing import parse_line as parse  # noqa: F401


def fields(body: str) -> dict[str, str]:
    """``'READY,fw=1.0.0,proto=1,id=17'`` -> ``{'': 'READY', 'fw': '1.0.0', 'proto': '1', 'id': '17'}``.

    A key given twice raises FieldError naming it, as tools/framing.parse_fields does: a
    test that kept the last ``id=`` of ``id=5,id=7`` would pass on a lamp that is wrong.
    """
    word, *items = body.split(",")
    out = {"": word}
    for item in items:
        key, _, value = item.partition("=")
        if key in out:
            raise FieldError(f"the field {key!r} appears twice ({key}={out[key]}, {key}={value}): {body!r}")
        out[key] = value
    return out


class LampLink:
    """One serial session (``url``: a device or ``socket://127.0.0.1:PORT``)."""

    def __init__(self, url: str, timeout: float = 3.0):
        self.timeout = timeout
        self.port = serial.serial_for_url(url, baudrate=115200, timeout=0.05)
        self._buf = b""
        self.received: list[bytes] = []     # every complete line read, in order

    def close(self) -> None:
        self.port.close()

    def __enter__(self) -> "LampLink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def write(self, data: bytes) -> None:
        self.port.write(data)

    def read_line(self, timeout: float | None = None) -> bytes | None:
        """The next complete line (with its ``\\n``), or None after ``timeout`` seconds."""
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        while b"\n" not in self._buf:
            if time.monotonic() >= deadline:
                return None
            self._buf += self.port.read(256)
        line, _, self._buf = self._buf.partition(b"\n")
        line += b"\n"
        self.received.append(line)
        return line

    def wait_for(self, word: str, timeout: float | None = None) -> str:
        """Skip lines until one whose body starts with ``word`` (e.g. "READY"); its body."""
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        while True:
            line = self.read_line(max(0.0, deadline - time.monotonic()))
            if line is None:
                raise TimeoutError(f"no {word} line from the lamp within the timeout")
            try:
                body = parse(line)
            except ProtocolError:
                continue
            if body.split(",")[0] == word:
                return body

    def request(self, body: str, timeout: float | None = None) -> str:
        """Send one request and return the body of the next valid reply line."""
        self.write(frame(body))
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        while True:
            line = self.read_line(max(0.0, deadline - time.monotonic()))
            if line is None:
                raise TimeoutError(f"no reply to {body!r}")
            try:
                reply = parse(line)
            except ProtocolError:
                continue
            if reply.split(",")[0] != "READY":
                return reply

    def set_id(self, lamp_id: int) -> None:
        """SETID and check the ``OK,SETID,<ID>`` reply."""
        reply = self.request(f"SETID,{lamp_id}")
        if reply != f"OK,SETID,{lamp_id}":
            raise ProtocolError(f"SETID,{lamp_id} answered {reply!r}")

    def get_id(self) -> int | None:
        reply = self.request("GETID")
        word, _, value = reply.partition(",")
        if word != "ID":
            raise ProtocolError(f"GETID answered {reply!r}")
        return None if value == "none" else int(value)
