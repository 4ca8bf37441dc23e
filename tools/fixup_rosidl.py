"""Fix-ups the PyPI ros-jazzy-* wheels need before a rosidl interface package builds.

The wheels were built in a manylinux container whose CPython lived under
``/opt/python/cp311-cp311``; that prefix is baked into the CMake export files of every
``*__rosidl_generator_py`` target.  CMake then stops with "Imported target ... includes
non-existent path".  This script rewrites those paths, inside the venv only, to the running
interpreter's include directory and the venv's site-packages.  It is idempotent.
"""
import glob
import os
import sys
import sysconfig

BAKED_PREFIX = "/opt/python/cp311-cp311"


def main(venv):
    include = sysconfig.get_paths()["include"]
    site = os.path.join(venv, "lib", "python%d.%d" % sys.version_info[:2], "site-packages")
    if not os.path.isfile(os.path.join(include, "Python.h")):
        sys.exit("fixup_rosidl: Python.h not found in %s" % include)
    replacements = [
        (BAKED_PREFIX + "/include/python3.11", include),
        (BAKED_PREFIX + "/lib/python3.11/site-packages", site),
    ]
    changed = 0
    for path in glob.glob(os.path.join(venv, "share", "*", "cmake", "*.cmake")):
        with open(path, encoding="utf-8") as f:
            text = f.read()
        if BAKED_PREFIX not in text:
            continue
        new = text
        for old, repl in replacements:
            new = new.replace(old, repl)
        if BAKED_PREFIX in new:
            sys.exit("fixup_rosidl: unknown baked path left in %s" % path)
        with open(path, "w", encoding="utf-8") as f:
            f.write(new)
        changed += 1
    print("fixup_rosidl: rewrote %d CMake export files" % changed)


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: fixup_rosidl.py VENV")
    main(os.path.abspath(sys.argv[1]))
