"""``stillpoint keygen``: strong random API keys and zenoh credentials.

``stillpoint keygen`` prints one API key (``secrets.token_urlsafe(32)``: 256 bits).
``stillpoint keygen --out DIR`` writes the secrets of the compose deployment
(docs/DEPLOY.md, "Secrets"), each file mode 0600 in a directory of mode 0700, and refuses
to overwrite existing ones unless ``--force``:

    keys.env                    STILLPOINT_API_KEY=... and STILLPOINT_VIEWER_KEY=...
    zenoh_users                 the router's user:password dictionary
    zenoh_<user>_password       each client's password (camera, stillpoint, viewer) and
                                the routers' own (router: the mesh of the cluster compose)
"""

from __future__ import annotations

import argparse
import os
import secrets
import sys
from pathlib import Path

from service.settings import key_weakness

ZENOH_USERS = ("camera", "stillpoint", "viewer", "router")
"""zenoh users of the compose deployments: cameras, the service, viewers (see the ACL of
deploy/zenoh-router.json5), and the routers of the cluster's mesh, which authenticate to
each other (deploy/zenoh-router-cluster.json5)."""


def new_key() -> str:
    """A fresh API key: 32 random bytes, URL-safe base64 (43 characters)."""
    key = secrets.token_urlsafe(32)
    assert key_weakness(key) is None
    return key


def secret_files() -> dict[str, str]:
    """File name -> content of every secret of the compose deployment (fresh values)."""
    passwords = {user: secrets.token_urlsafe(24) for user in ZENOH_USERS}
    files = {
        "keys.env": f"STILLPOINT_API_KEY={new_key()}\nSTILLPOINT_VIEWER_KEY={new_key()}\n",
        "zenoh_users": "".join(f"{user}:{pw}\n" for user, pw in passwords.items()),
    }
    files.update({f"zenoh_{user}_password": f"{pw}\n" for user, pw in passwords.items()})
    return files


def write_secrets(out: Path, *, force: bool = False) -> list[Path]:
    """Write :func:`secret_files` into ``out``; FileExistsError unless ``force``."""
    files = secret_files()
    out.mkdir(parents=True, exist_ok=True, mode=0o700)
    out.chmod(0o700)
    existing = [out / name for name in files if (out / name).exists()]
    if existing and not force:
        raise FileExistsError(
            f"{existing[0]} exists: keep it, or pass --force to replace every secret"
        )
    written = []
    for name, content in files.items():
        path = out / name
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(content)
        path.chmod(0o600)
        written.append(path)
    return written


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, help="write the compose deployment's secrets here")
    parser.add_argument("--force", action="store_true", help="replace existing secret files")


def run(args: argparse.Namespace) -> int:
    if args.out is None:
        print(new_key())
        return 0
    try:
        written = write_secrets(args.out, force=args.force)
    except (FileExistsError, OSError) as exc:
        print(f"stillpoint keygen: {exc}", file=sys.stderr)
        return 1
    for path in written:
        print(f"wrote {path}")
    return 0
