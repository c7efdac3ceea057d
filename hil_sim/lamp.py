"""A simulated lamp: the real firmware image on libsimavr, driven from Python.

    from hil_sim.lamp import SimLamp

    with SimLamp(tmp_path) as lamp:                  # fresh EEPROM, build/firmware/lamp.hex
        ser = serial.serial_for_url(lamp.url, timeout=3)   # socket://127.0.0.1:PORT
        ...                                          # the connect resets the MCU: READY banner
    lamp.result                                      # LampExit after the `with`

    lamp = SimLamp(tmp_path, eeprom=tmp_path / "lamp.eeprom").start()
    tools.provision.main(["--port", lamp.url, "set-id", "17"])
    lamp.power_cycle()                               # stop, keep the EEPROM file, boot again
    lamp.stop()

Each ``SimLamp`` is one ``lamp_sim`` process (hil_sim/src, see hil_sim/README.md) with its
own port and files, so several can run at once.  Files default to names inside ``workdir``:
``eeprom.bin`` (1024 bytes, created erased = 0xFF when missing, written through at every byte the
firmware programs), ``led.edges`` (exact edge log: ``<cycle> <level> <simavr_cycle>`` lines),
``uart.log`` (every byte the MCU sent); ``vcd`` is written only when given.

Timing: with nobody connected the simulation runs free, up to ~4.7x faster than real time
on an idle core; it is paced to wall time while a TCP client is connected or the bootloader
runs, so serial timeouts behave as with hardware.  ``seconds`` limits *simulated* time.

Missing builds are made on first use through the project's Makefiles
(``make -C firmware`` and ``make -C hil_sim``); a failed build raises ``BuildError``.
"""
from __future__ import annotations

import atexit
import signal
import subprocess
import threading
import time
import weakref
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BUILD = ROOT / "build"
F_CPU_HZ = 16_000_000

EXIT_DONE = 0        # time limit reached, or stopped (SIGTERM/SIGINT)
EXIT_ERROR = 1       # files, socket
EXIT_USAGE = 2
EXIT_CUT = 3         # power cut (EEPROM write count, cycle, or cut_power())
EXIT_CRASH = 4       # the firmware crashed the simulated core
EXIT_HALT = 5        # sleep with interrupts disabled


class BuildError(RuntimeError):
    """``make`` failed for the firmware or the harness."""


class LampError(RuntimeError):
    """The harness did not start, or ended in a way the caller did not ask for."""


_built: set[str] = set()
_live: "weakref.WeakSet[SimLamp]" = weakref.WeakSet()


@atexit.register
def _stop_leftovers() -> None:
    """A caller that forgot stop() (or failed before it) must not leave harnesses behind."""
    for lamp in list(_live):
        if lamp.running:
            lamp._proc.kill()


def build(subdir: str) -> Path:
    """Run ``make -C <subdir>`` into build/<subdir> once per process; returns that directory."""
    out = BUILD / subdir
    if subdir not in _built:
        proc = subprocess.run(
            ["make", "--no-print-directory", "-C", str(ROOT / subdir), f"BUILD={out}"],
            capture_output=True, text=True)
        if proc.returncode != 0:
            raise BuildError(f"make -C {subdir} failed:\n{proc.stdout}{proc.stderr}")
        _built.add(subdir)
    return out


def harness_path() -> Path:
    """The lamp_sim binary, built if missing."""
    return build("hil_sim") / "lamp_sim"


def optiboot_path() -> Path:
    """Optiboot for the atmega328p as hil_sim builds it (1 KiB boot section at 0x7C00)."""
    return build("hil_sim") / "optiboot_atmega328.hex"


def firmware_path(kind: str = "hex") -> Path:
    """build/firmware/lamp.hex (the image users flash) or lamp.elf, built if missing."""
    if kind not in ("hex", "elf"):
        raise ValueError(f"firmware kind must be 'hex' or 'elf', got {kind!r}")
    return build("firmware") / f"lamp.{kind}"


@dataclass
class LampExit:
    """How a lamp_sim run ended: the final status line, parsed.

    ``kind`` is DONE (time limit), STOP (stop()), CUT (power cut) or END (crash/halt);
    ``fields`` holds its integer fields: eeprom_writes, cycle, edges, snapped, uart_in,
    uart_out; ``reason`` is eeprom/cycle/signal for a CUT, crash/halt for END.
    """
    returncode: int
    kind: str
    reason: str | None = None
    fields: dict[str, float] = field(default_factory=dict)
    line: str = ""

    @property
    def cycle(self) -> int:
        return int(self.fields["cycle"])

    @property
    def eeprom_writes(self) -> int:
        return int(self.fields["eeprom_writes"])


def parse_status(line: str) -> tuple[str, dict[str, str]]:
    """``'CUT reason=eeprom cycle=12'`` -> ``('CUT', {'reason': 'eeprom', 'cycle': '12'})``."""
    word, *rest = line.split()
    values = {}
    for item in rest:
        key, sep, value = item.partition("=")
        if sep:
            values[key] = value
    return word, values


class SimLamp:
    """One simulated lamp (a lamp_sim process).  Start with ``start()`` or ``with``.

    Parameters (paths may be str or Path; relative ones are taken as they are):
      workdir      directory for the default files; created if missing.
      firmware     application image (.hex or .elf).  Default: build/firmware/lamp.hex.
                   ``None`` together with ``bootloader`` gives a board with a bootloader
                   only; pass ``firmware=False`` for that (``None`` means the default).
      eeprom       EEPROM file (default workdir/eeprom.bin); missing = erased lamp.
      vcd          VCD output (1 ns, wire ``led``); default none.
      edges        exact edge log (default workdir/led.edges).
      uart_log     MCU output log (default workdir/uart.log).
      bootloader   False, True (hil_sim's Optiboot build) or a HEX path.  With a
                   bootloader the reset vector points into it (BOOTRST).
      flash        whole-flash file kept across runs (e.g. what avrdude wrote); default none.
      port         TCP port, 0 = any free port (default), None = no socket.
      reset_on_connect  a new TCP client resets the MCU with EXTRF (default True).
      realtime     pace to wall time even with no client.
      seconds      stop after this much simulated time (default: run until stop()).
      cut_after_eeprom_writes, cut_at_cycle   cut the power at that instant (exit CUT).
      progress     the harness adds a ``TIME cycle=<c>`` event every simulated second.
      start_timeout  seconds to wait for the harness to come up.
    """

    def __init__(self, workdir, *, firmware=None, eeprom=None, vcd=None, edges=None,
                 uart_log=None, bootloader=False, flash=None, port: int | None = 0,
                 reset_on_connect: bool = True, realtime: bool = False,
                 seconds: float | None = None, cut_after_eeprom_writes: int | None = None,
                 cut_at_cycle: int | None = None, progress: bool = False,
                 start_timeout: float = 10.0):
        self.workdir = Path(workdir)
        self.workdir.mkdir(parents=True, exist_ok=True)
        if firmware is None:
            firmware = firmware_path("hex")
        elif firmware is False:
            firmware = None
        if firmware is None and not bootloader and flash is None:
            raise ValueError("nothing to run: give firmware, bootloader or flash")
        if bootloader is True:
            bootloader = optiboot_path()
        self.firmware = Path(firmware) if firmware else None
        self.bootloader = Path(bootloader) if bootloader else None
        self.flash = Path(flash) if flash else None
        self.eeprom = Path(eeprom) if eeprom else self.workdir / "eeprom.bin"
        self.vcd = Path(vcd) if vcd else None
        self.edges_path = Path(edges) if edges else self.workdir / "led.edges"
        self.uart_log = Path(uart_log) if uart_log else self.workdir / "uart.log"
        self.stderr_path = self.workdir / "lamp_sim.stderr"
        if port is not None and not 0 <= port <= 65535:
            raise ValueError(f"port must be 0..65535 or None, got {port}")
        if seconds is not None and not seconds > 0:
            raise ValueError(f"seconds must be > 0, got {seconds}")
        for name, value in (("cut_after_eeprom_writes", cut_after_eeprom_writes),
                            ("cut_at_cycle", cut_at_cycle)):
            if value is not None and value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        self.requested_port = port
        self.reset_on_connect = reset_on_connect
        self.realtime = realtime
        self.seconds = seconds
        self.cut_after_eeprom_writes = cut_after_eeprom_writes
        self.cut_at_cycle = cut_at_cycle
        self.progress = progress
        self.start_timeout = start_timeout
        self.port: int | None = None
        self.events: list[str] = []       # every status line of the current run, in order
        self.result: LampExit | None = None
        self._proc: subprocess.Popen | None = None
        self._reader: threading.Thread | None = None
        self._lock = threading.Condition()

    # -- process ------------------------------------------------------------------------
    def command(self) -> list[str]:
        """The lamp_sim command line for the current settings."""
        cmd = [str(harness_path()), "--exit-with-parent"]
        if self.firmware:
            cmd += ["--firmware", str(self.firmware)]
        if self.bootloader:
            cmd += ["--bootloader", str(self.bootloader)]
        if self.flash:
            cmd += ["--flash", str(self.flash)]
        cmd += ["--eeprom", str(self.eeprom), "--edges", str(self.edges_path),
                "--uart-log", str(self.uart_log)]
        if self.vcd:
            cmd += ["--vcd", str(self.vcd)]
        if self.requested_port is not None:
            cmd += ["--port", str(self.requested_port)]
        if not self.reset_on_connect:
            cmd.append("--no-reset-on-connect")
        if self.realtime:
            cmd.append("--realtime")
        if self.seconds is not None:
            cmd += ["--seconds", repr(float(self.seconds))]
        if self.cut_after_eeprom_writes is not None:
            cmd += ["--cut-after-eeprom-writes", str(self.cut_after_eeprom_writes)]
        if self.cut_at_cycle is not None:
            cmd += ["--cut-at-cycle", str(self.cut_at_cycle)]
        if self.progress:
            cmd.append("--progress")
        return cmd

    def start(self) -> "SimLamp":
        """Start the harness; returns once it listens (``.port``/``.url`` are then set)."""
        if self.running:
            raise LampError("this lamp is already running")
        if self.firmware and not self.firmware.exists():
            raise LampError(f"firmware image {self.firmware} does not exist")
        cmd = self.command()
        self.events = []
        self.result = None
        self.port = None
        with open(self.stderr_path, "wb") as err:
            self._proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True,
                                          bufsize=1)
        _live.add(self)
        self._reader = threading.Thread(target=self._read_status, daemon=True)
        self._reader.start()
        if self.requested_port is not None:
            self.wait_for_event("PORT", timeout=self.start_timeout)
        return self

    def _read_status(self) -> None:
        proc = self._proc
        for line in proc.stdout:
            line = line.strip()
            if not line:
                continue
            with self._lock:
                self.events.append(line)
                if line.startswith("PORT "):
                    self.port = int(line.split()[1])
                self._lock.notify_all()
        proc.wait()
        with self._lock:
            self.result = self._exit_from(proc.returncode)
            self._lock.notify_all()

    def _exit_from(self, returncode: int) -> LampExit:
        for line in reversed(self.events):
            word, values = parse_status(line)
            if word in ("DONE", "STOP", "CUT", "END"):
                fields = {k: float(v) for k, v in values.items() if k != "reason"}
                return LampExit(returncode, word, values.get("reason"), fields, line)
        return LampExit(returncode, "FAILED", None, {}, "")

    @property
    def running(self) -> bool:
        return self._proc is not None and self._proc.poll() is None and self.result is None

    @property
    def url(self) -> str:
        """pyserial URL of the lamp's UART: ``socket://127.0.0.1:PORT``."""
        if self.port is None:
            raise LampError("the lamp has no TCP port (not started, or port=None)")
        return f"socket://127.0.0.1:{self.port}"

    def wait_for_event(self, word: str, timeout: float, after: int = 0) -> str:
        """Wait for a status line starting with ``word`` (e.g. "RESET") among events[after:]."""
        deadline = time.monotonic() + timeout
        with self._lock:
            while True:
                for line in self.events[after:]:
                    if line.split()[0] == word:
                        return line
                if self.result is not None:
                    raise LampError(f"lamp_sim ended ({self.result.line or self.result.returncode}) "
                                    f"before {word}; stderr: {self.stderr_text()[-2000:]}")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise LampError(f"no {word} from lamp_sim within {timeout} s")
                self._lock.wait(left)

    def wait(self, timeout: float) -> LampExit:
        """Wait for the run to end by itself (time limit, power cut, crash)."""
        deadline = time.monotonic() + timeout
        with self._lock:
            while self.result is None:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise LampError(f"lamp_sim still running after {timeout} s")
                self._lock.wait(left)
            return self.result

    def _signal(self, sig: int, timeout: float) -> LampExit:
        if self._proc is None:
            raise LampError("this lamp was never started")
        if self.result is None and self._proc.poll() is None:
            self._proc.send_signal(sig)
        try:
            return self.wait(timeout)
        except LampError:
            self._proc.kill()
            self._proc.wait()
            raise

    def stop(self, timeout: float = 10.0) -> LampExit:
        """Stop cleanly (EEPROM and flash files saved).  Returns the LampExit."""
        return self._signal(signal.SIGTERM, timeout)

    def cut_power(self, timeout: float = 10.0) -> LampExit:
        """Cut the power now: same files saved, exit kind CUT."""
        return self._signal(signal.SIGUSR1, timeout)

    def power_cycle(self, **changes) -> LampExit:
        """Stop (if running) and start again with the same EEPROM file.

        ``changes`` updates settings for the new run first, e.g.
        ``power_cycle(cut_after_eeprom_writes=None, seconds=0.5)``.  Edge/UART logs of
        the new run overwrite the old ones.  Returns the previous run's LampExit.
        """
        previous = self.stop() if self.running else self.result
        for key, value in changes.items():
            if key == "port":
                key = "requested_port"
            if not hasattr(self, key):
                raise TypeError(f"unknown SimLamp setting {key!r}")
            setattr(self, key, value)
        self.start()
        return previous

    def __enter__(self) -> "SimLamp":
        return self.start()

    def __exit__(self, *exc) -> None:
        if self._proc is not None and self.result is None:
            self.stop()

    # -- outputs ------------------------------------------------------------------------
    def read_edges(self):
        """(cycles, levels) of the current/last run as int64/uint8 arrays (exact cycles)."""
        from hil_sim.edges import read_edges
        return read_edges(self.edges_path)

    def uart_text(self) -> str:
        """Everything the MCU sent so far in this run, decoded as latin-1."""
        try:
            return self.uart_log.read_bytes().decode("latin-1")
        except FileNotFoundError:
            return ""

    def stderr_text(self) -> str:
        try:
            return self.stderr_path.read_text(errors="replace")
        except FileNotFoundError:
            return ""

    def eeprom_bytes(self) -> bytes:
        """The EEPROM file's content (as saved at the last stop or power cut)."""
        return self.eeprom.read_bytes()


def provision_eeprom(workdir, lamp_id: int, eeprom=None, **lamp_args) -> Path:
    """An EEPROM file that holds ``lamp_id``, made as on a real lamp: boot with ``eeprom``
    (default workdir/eeprom.bin; erased if missing), send SETID over the serial protocol,
    stop.  Returns the file's path."""
    from hil_sim.serial_link import LampLink

    lamp = SimLamp(workdir, eeprom=eeprom, **lamp_args)
    with lamp:
        with LampLink(lamp.url) as link:
            link.wait_for("READY")
            link.set_id(lamp_id)
    return lamp.eeprom

