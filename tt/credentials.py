"""`tt credentials DIR`: make a deployment's credentials (runtime/credentials.py): a private CA, and per
identity a certificate (CN = the identity), its key and a password, plus the user:password dictionary that
listeners check. Every process then runs with `--credentials DIR` (or [bus] credentials = "DIR").

`tt up` and `tt bench` make fresh ones per run by themselves; this command is for deployments that outlive
one run: docker compose, a lab's hosts. Give each host only the files of the identities it runs."""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import os
import secrets
import shutil
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from runtime.bus_config import IDENTITIES
from runtime.credentials import CA_FILE, USERS_FILE

#: Validity of generated certificates: long enough for a lab's deployment, short enough to be renewed.
VALID_DAYS = 365


def write_credentials(directory: Path, identities: tuple[str, ...], hosts: tuple[str, ...] = ()) -> None:
    """A fresh CA and one certificate, key and password per identity in `directory` (created 0700).

    `hosts` are extra DNS names the certificates are valid for (the router's host name in a lab; loopback
    and localhost are always in). The CA's private key exists only in memory: nobody can sign a new
    identity for this deployment later, so a leaked directory is replaced, not extended.
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    for name in identities:
        if not name or not name.replace("_", "").isalnum():
            raise ValueError(f"identity {name!r}: use letters, digits and '_' only")
    directory.mkdir(parents=True, exist_ok=True)
    directory.chmod(0o700)
    now = datetime.datetime.now(datetime.UTC)
    start, end = now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=VALID_DAYS)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "tt-stack deployment CA")])
    ca_cert = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name)
               .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
               .not_valid_before(start).not_valid_after(end)
               .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
               .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                            content_commitment=False, key_encipherment=False,
                                            data_encipherment=False, key_agreement=False, encipher_only=False,
                                            decipher_only=False), critical=True)
               .sign(ca_key, hashes.SHA256()))
    _write(directory / CA_FILE, ca_cert.public_bytes(serialization.Encoding.PEM))
    users = []
    for name in identities:
        key = ec.generate_private_key(ec.SECP256R1())
        names = [x509.DNSName("localhost"), x509.DNSName(name.replace("_", "-")),
                 *(x509.DNSName(h) for h in hosts), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
        cert = (x509.CertificateBuilder()
                .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
                .issuer_name(ca_name).public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(start).not_valid_after(end)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.SubjectAlternativeName(names), critical=False)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .sign(ca_key, hashes.SHA256()))
        _write(directory / f"{name}.pem", cert.public_bytes(serialization.Encoding.PEM))
        _write(directory / f"{name}.key", key.private_bytes(serialization.Encoding.PEM,
                                                            serialization.PrivateFormat.PKCS8,
                                                            serialization.NoEncryption()))
        password = secrets.token_urlsafe(24)
        _write(directory / f"{name}.password", (password + "\n").encode())
        users.append(f"{name}:{password}")
    _write(directory / USERS_FILE, ("\n".join(users) + "\n").encode())


def _write(path: Path, data: bytes) -> None:
    """Write `data` to a file that only its owner can read, from the first byte on."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    path.chmod(0o600)


@contextmanager
def run_credentials(identities: tuple[str, ...]) -> Iterator[Path]:
    """Fresh credentials for one run (`tt up`, `tt bench`), in a private temporary directory that is removed
    when the run ends: nothing outside the run's own processes can join its bus."""
    directory = Path(tempfile.mkdtemp(prefix="tt-credentials-"))
    try:
        write_credentials(directory, identities)
        yield directory
    finally:
        shutil.rmtree(directory, ignore_errors=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tt credentials", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("directory", type=Path, help="where to write them (created with mode 0700)")
    parser.add_argument("--host", action="append", default=[], metavar="NAME",
                        help="a DNS name the certificates are also valid for (repeatable; localhost and "
                             "127.0.0.1 always are)")
    parser.add_argument("--force", action="store_true", help="replace credentials already in DIRECTORY")
    args = parser.parse_args(argv)
    if (args.directory / "ca.pem").exists() and not args.force:
        print(f"tt credentials: {args.directory} already holds credentials; --force replaces them (every "
              f"process of the deployment then needs the new ones)", file=sys.stderr)
        return 2
    try:
        write_credentials(args.directory, IDENTITIES, tuple(args.host))
    except (OSError, ValueError) as exc:
        print(f"tt credentials: {exc}", file=sys.stderr)
        return 2
    print(f"tt credentials: {args.directory}: a new CA and credentials for {', '.join(IDENTITIES)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
