"""Bridge keys from the command line.

    python3 -m piezo_core.bridge_key new FILE     # a new random 32-byte key, hex, mode 600
    python3 -m piezo_core.bridge_key check FILE   # is FILE a usable key file? (never prints the key)

Give the same file to the target (``key_file``) and the loop node (``bridge_key_file``).
"""
import argparse
import sys

from .bridge_protocol import load_key, write_key
from .validation import PiezoValueError


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python3 -m piezo_core.bridge_key", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("new", help="create FILE (refused if it exists) with a new random key").add_argument("file")
    sub.add_parser("check", help="check FILE's permissions and content").add_argument("file")
    a = ap.parse_args(argv)
    try:
        if a.cmd == "new":
            write_key(a.file)
            print("wrote a new bridge key to %s (mode 600)" % a.file)
        else:
            print("%s: a usable bridge key of %d bytes" % (a.file, len(load_key(a.file))))
    except FileExistsError:
        print("error: %s exists; a key is never overwritten" % a.file, file=sys.stderr)
        return 2
    except (OSError, PiezoValueError) as exc:
        print("error: %s" % exc, file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
