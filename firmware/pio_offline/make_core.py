"""Lay out a PlatformIO core dir in which `pio run` builds the lamp firmware offline.

    python make_core.py CORE_DIR        (run it with the venv's python)

It installs, by hand, the four packages that `platform = atmelavr` + `framework = arduino`
would otherwise fetch from the PlatformIO registry:

    CORE_DIR/platforms/atmelavr/           this folder's atmelavr/, the platform
    CORE_DIR/packages/toolchain-atmelavr/  bin/ -> Debian's /usr/bin/avr-*
    CORE_DIR/packages/framework-arduino-avr/  cores/ variants/ libraries/ -> Debian's
                                           arduino-core-avr
    CORE_DIR/packages/tool-scons/          scons.py running the venv's SCons (PyPI)

Each gets the `.piopm` file that a registry install would write. PlatformIO picks an
installed package only if the requested owner and version match it; anything that does
not match, it goes to fetch from the registry. So the versions written here are checked
against what platform.json and PlatformIO's own core dependencies ask for, and the
script stops if they disagree.

Debian 12 packages used: gcc-avr, binutils-avr, avr-libc, arduino-core-avr.
"""
import glob
import json
import os
import re
import shutil
import subprocess
import sys
from os.path import dirname, isdir, join, realpath

import SCons
from platformio.dependencies import get_core_dependencies
from platformio.package.meta import PackageSpec
from semantic_version import Version

HERE = dirname(realpath(__file__))
ARDUINO_AVR = "/usr/share/arduino/hardware/arduino/avr"
OWNER = "platformio"  # the owner platform.json and PlatformIO's core ask for


def write_json(path, data):
    with open(path, "w", encoding="utf-8") as f:
        json.dump(data, f, indent=2)
        f.write("\n")


def check_version(name, version, requirement):
    """PlatformIO would skip the package and go to the registry if this failed."""
    if Version(version) not in PackageSpec(name=name, requirements=requirement).requirements:
        sys.exit(f"make_core: {name} {version} does not satisfy {requirement}")


def piopm(pkg_type, name, version, requirement):
    """The metadata PlatformIO writes next to a package it installed from the registry."""
    spec = {"owner": OWNER, "id": None, "name": name, "requirements": requirement, "uri": None}
    return {"type": pkg_type, "name": name, "version": version, "spec": spec}


def fresh_dir(path):
    if isdir(path) or os.path.islink(path):
        shutil.rmtree(path)
    os.makedirs(path)
    return path


def install_tool(core, name, version, requirement, manifest_extra=None):
    check_version(name, version, requirement)
    pkg_dir = fresh_dir(join(core, "packages", name))
    write_json(join(pkg_dir, "package.json"),
               {"name": name, "version": version, **(manifest_extra or {})})
    write_json(join(pkg_dir, ".piopm"), piopm("tool", name, version, requirement))
    return pkg_dir


def gcc_avr_version():
    """avr-gcc 5.4.0 -> 1.50400.0, PlatformIO's scheme for toolchain versions."""
    out = subprocess.run(["avr-gcc", "-dumpversion"], check=True,
                         capture_output=True, text=True).stdout.strip()
    major, minor, patch = (int(x) for x in (out.split(".") + ["0", "0"])[:3])
    return f"1.{major}{minor:02d}{patch:02d}.0", out


def arduino_core_version():
    """The `version=` line of Debian's platform.txt, e.g. 1.8.7."""
    with open(join(ARDUINO_AVR, "platform.txt"), encoding="utf-8") as f:
        m = re.search(r"^version=(\S+)$", f.read(), re.M)
    if not m:
        sys.exit(f"make_core: no version= in {ARDUINO_AVR}/platform.txt")
    return m.group(1)


def scons_package_version():
    """SCons 4.8.1 -> 4.40801.0, the tool-scons version scheme."""
    major, minor, patch = (int(x) for x in SCons.__version__.split(".")[:3])
    return f"{major}.{major}{minor:02d}{patch:02d}.0"


def main():
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    core = os.path.abspath(sys.argv[1])
    os.makedirs(core, exist_ok=True)
    platform = json.load(open(join(HERE, "atmelavr", "platform.json"), encoding="utf-8"))
    wanted = platform["packages"]

    # Toolchain: every Debian avr-* program (gcc-avr, binutils-avr).
    version, gcc = gcc_avr_version()
    name = "toolchain-atmelavr"
    pkg_dir = install_tool(core, name, version, wanted[name]["version"],
                           {"description": f"Debian gcc-avr {gcc} (symlinks to /usr/bin)"})
    os.makedirs(join(pkg_dir, "bin"))
    programs = sorted(glob.glob("/usr/bin/avr-*"))
    if "/usr/bin/avr-gcc" not in programs:
        sys.exit("make_core: /usr/bin/avr-gcc missing (apt-get install gcc-avr avr-libc)")
    for prog in programs:
        os.symlink(prog, join(pkg_dir, "bin", os.path.basename(prog)))

    # Arduino core: Debian's arduino-core-avr.
    name = "framework-arduino-avr"
    pkg_dir = install_tool(core, name, arduino_core_version(), wanted[name]["version"],
                           {"description": f"Debian arduino-core-avr ({ARDUINO_AVR})"})
    for sub in ("cores", "variants", "libraries"):
        os.symlink(join(ARDUINO_AVR, sub), join(pkg_dir, sub))

    # SCons: PlatformIO runs `python <tool-scons>/scons.py` with the venv's python.
    name = "tool-scons"
    pkg_dir = install_tool(core, name, scons_package_version(), get_core_dependencies()[name],
                           {"description": f"SCons {SCons.__version__} from PyPI (venv)"})
    with open(join(pkg_dir, "scons.py"), "w", encoding="utf-8") as f:
        f.write("import sys\n\nimport SCons.Script\n\nsys.exit(SCons.Script.main())\n")

    # The platform itself; `platform = atmelavr` asks for no owner or version.
    pf_dir = join(core, "platforms", "atmelavr")
    if isdir(pf_dir):
        shutil.rmtree(pf_dir)
    shutil.copytree(join(HERE, "atmelavr"), pf_dir,
                    ignore=shutil.ignore_patterns("__pycache__"))
    write_json(join(pf_dir, ".piopm"),
               piopm("platform", "atmelavr", platform["version"], None))

    print(f"make_core: {core} ready (avr-gcc {gcc}, arduino-core-avr "
          f"{arduino_core_version()}, SCons {SCons.__version__})")


if __name__ == "__main__":
    main()
