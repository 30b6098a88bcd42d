"""``quadd keygen FILE`` — write a new shared key for the inbound channel (mode 0600)."""

from __future__ import annotations

import argparse
import sys

from quadd.link.auth import write_key


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("keygen", help="write a new HMAC key file for the inbound channel",
                       description="Write a random 256-bit key as hex to FILE with mode 0600. "
                       "Copy it to the ground peer (keeping the mode) and set link.key_file.")
    p.add_argument("file", metavar="FILE")
    p.add_argument("--force", action="store_true", help="overwrite an existing file")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    try:
        write_key(args.file, force=args.force)
    except FileExistsError:
        print(f"quadd keygen: {args.file} exists (use --force to replace it)", file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"quadd keygen: {args.file}: {exc.strerror}", file=sys.stderr)
        return 1
    print(f"wrote a new key to {args.file} (mode 0600)")
    return 0
