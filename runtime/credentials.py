"""Credentials of a deployment: a private certificate authority and, per identity (a service, the router,
the operator's tools `tt`), a certificate whose common name is the identity, its key and a password.

Why both: mutual TLS gives every link, in both directions, the identity of the process at the other end
(the certificate's common name), which is what the access-control rules are written against. Zenoh's
user/password authentication only tells the listening side who connected, so on a peer-to-peer link the
connecting side would not know whom it talks to; it is kept as a second factor that the router and every
listening peer check against the dictionary (`users.txt`).

A directory of credentials (`tt credentials DIR`; `tt up` makes a fresh one per run):

    ca.pem                  the deployment's CA certificate (every process); its key is not kept
    <identity>.pem, .key    the identity's certificate (CN = identity) and private key
    <identity>.password     the identity's password
    users.txt               "user:password" per line: only listeners (the router, listening peers) need it

The directory is mode 0700 and every file 0600: the files belong to the user who runs the stack. This
module only reads them; tt/credentials.py makes them (`tt credentials DIR`, and per run in `tt up`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

CA_FILE = "ca.pem"
USERS_FILE = "users.txt"


@dataclass(frozen=True)
class Identity:
    """The files one process presents on the bus."""

    name: str
    ca: Path  #: the CA certificate every peer's certificate must be signed by
    certificate: Path
    private_key: Path
    password: str
    users: Path | None  #: the dictionary of user:password, for a process that listens (None if absent)


class CredentialsError(ValueError):
    """The credentials directory is missing a file, or a file is unreadable: names the file."""


def identity_from(directory: Path, name: str) -> Identity:
    """Identity `name`'s files in `directory`, checked to exist and be readable."""
    if not directory.is_dir():
        raise CredentialsError(f"credentials: {directory} is not a directory (make one with `tt credentials DIR`)")
    paths = {"ca": directory / CA_FILE, "certificate": directory / f"{name}.pem",
             "private_key": directory / f"{name}.key", "password": directory / f"{name}.password"}
    for what, path in paths.items():
        if not path.is_file():
            raise CredentialsError(f"credentials: {path} is missing (the {what.replace('_', ' ')} of identity "
                                   f"{name!r}; `tt credentials DIR` writes one for every service)")
        if not os.access(path, os.R_OK):
            raise CredentialsError(f"credentials: {path} is not readable by this user")
    password = paths["password"].read_text().strip()
    if not password or ":" in password or "\n" in password:
        raise CredentialsError(f"credentials: {paths['password']} must hold one password without ':'")
    users = directory / USERS_FILE
    return Identity(name, paths["ca"], paths["certificate"], paths["private_key"], password,
                    users if users.is_file() else None)
