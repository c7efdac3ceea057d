"""The receiver's C kernels: each ``NAME.c``, beside the module that uses it, compiled once into a
shared library and loaded with ctypes (the lowest layer: it imports no other receiver module).

The library is cached per source (the SHA-256 of it and of the local headers it
includes) in $VLP_CACHE_DIR, else $XDG_CACHE_HOME/vlp or ~/.cache/vlp, so an edited source is
rebuilt and concurrent processes (eval workers) share one build: each writes its own temporary
file and renames it into place.  Compiler: $CC, else ``cc`` (`make setup` installs gcc).
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import re
import subprocess
from pathlib import Path


class NativeBuildError(RuntimeError):
    """A C kernel could not be compiled (no compiler, or it failed)."""


def cache_dir() -> Path:
    if os.environ.get("VLP_CACHE_DIR"):
        return Path(os.environ["VLP_CACHE_DIR"])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "vlp"


def load(name: str, beside: str) -> ctypes.CDLL:
    """The shared library built from ``NAME.c`` beside the module file ``beside`` (its
    ``__file__``; built now if it is not in the cache).  NativeBuildError if it cannot be built."""
    source = Path(beside).with_name(f"{name}.c")
    text = source.read_bytes()
    # the source and the local headers it includes (#include "x.h", "../geometry/x.h")
    for header in re.findall(rb'^#include "([^"]+)"', text, flags=re.MULTILINE):
        text += (source.parent / header.decode()).read_bytes()
    digest = hashlib.sha256(text).hexdigest()[:16]
    library = cache_dir() / f"{name}-{digest}.so"
    if not library.exists():
        compiler = os.environ.get("CC", "cc")
        partial = library.with_name(f"{library.name}.{os.getpid()}.tmp")
        command = [compiler, "-O2", "-fno-math-errno", "-shared", "-fPIC", "-o", str(partial), str(source), "-lm"]
        try:
            library.parent.mkdir(parents=True, exist_ok=True)
            subprocess.run(command, check=True, capture_output=True, text=True)
            os.replace(partial, library)
        except subprocess.CalledProcessError as e:
            partial.unlink(missing_ok=True)
            raise NativeBuildError(f"{compiler} could not build {source}: {e.stderr.strip()}") from None
        except FileNotFoundError as e:
            if e.filename == compiler:
                raise NativeBuildError(f"building {source.name} needs a C compiler: {compiler!r} not found "
                                       "(`make setup` installs gcc; or set CC)") from None
            raise NativeBuildError(f"cannot build {source.name} into {library.parent}: {e} "
                                   "(set VLP_CACHE_DIR to a writable directory)") from None
        except OSError as e:
            raise NativeBuildError(f"cannot build {source.name} into {library.parent}: {e} "
                                   "(set VLP_CACHE_DIR to a writable directory)") from None
    return ctypes.CDLL(str(library))


def address(array) -> int:
    """The address of a numpy array's first element, for a C kernel: a third of the time of
    ``array.ctypes.data`` (whose __array_interface__ dict costs ~2 us, and a tracked frame
    hands its kernels over a hundred arrays).  Read-only or non-contiguous arrays take that
    slower path."""
    try:
        return ctypes.addressof(ctypes.c_char.from_buffer(array))
    except (TypeError, ValueError, BufferError):
        return array.ctypes.data
