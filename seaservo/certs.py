"""Certificates of a seaservo installation: one CA and one identity per host of the tether.

Owns making them with the ``openssl`` command line (no Python crypto dependency): a
self-signed CA (``ca.pem``, ``ca.key``; EC P-256) and, per identity, a key and a
certificate signed by it (``<name>.key``, ``<name>.pem``) whose common name is the identity
(the Zenoh access control matches it, ``cert_common_names``) and whose subject alternative
names are the host's names and addresses (the TLS client checks the address it dials
against them). Both usages (server and client) are set: each router listens and connects.

An installation's certificates are added to, never silently replaced: :func:`make_certs`
keeps an existing CA (it signs the new identities; without its key it refuses), and refuses
an identity whose files exist unless it is named in ``renew``, before writing anything.

Private keys are written with mode 0600. Nothing here does I/O at import time.
"""

from __future__ import annotations

import ipaddress
import os
import shutil
import subprocess
from collections.abc import Collection, Mapping, Sequence
from pathlib import Path

__all__ = [
    "DEFAULT_IDENTITIES",
    "CertError",
    "existing_identities",
    "make_ca",
    "make_certs",
    "make_identity",
    "san_entry",
]

#: The two identities of a tether and their default names / addresses (a BlueROV2's
#: companion is 192.168.2.2 on the tether, the topside computer 192.168.2.1).
DEFAULT_IDENTITIES: dict[str, list[str]] = {
    "vehicle": ["vehicle", "192.168.2.2", "127.0.0.1"],
    "topside": ["topside", "192.168.2.1", "127.0.0.1"],
}


class CertError(RuntimeError):
    """openssl is missing or refused; the message holds its output."""


def san_entry(value: str) -> str:
    """Return the subjectAltName entry of ``value``: ``IP:a.b.c.d`` for an address, else
    ``DNS:name``."""
    try:
        return f"IP:{ipaddress.ip_address(value)}"
    except ValueError:
        return f"DNS:{value}"


def _openssl(*args: str, cwd: Path) -> None:
    exe = shutil.which("openssl")
    if exe is None:
        raise CertError("the openssl command is not installed (Debian: apt-get install openssl)")
    proc = subprocess.run(
        [exe, *args], cwd=cwd, capture_output=True, text=True, check=False, timeout=60
    )
    if proc.returncode != 0:
        raise CertError(f"openssl {args[0]} failed: {proc.stderr.strip() or proc.stdout.strip()}")


def make_ca(out: Path, *, name: str = "seaservo-ca", days: int = 3650) -> tuple[Path, Path]:
    """Write a self-signed EC P-256 CA to ``out/ca.pem`` and ``out/ca.key``; return both paths.

    ``days``: validity in days.
    """
    out.mkdir(parents=True, exist_ok=True)
    _openssl(
        "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
        "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", str(days),
        "-subj", f"/CN={name}",
        "-addext", "basicConstraints=critical,CA:TRUE",
        "-addext", "keyUsage=critical,keyCertSign,cRLSign",
        cwd=out,
    )  # fmt: skip
    os.chmod(out / "ca.key", 0o600)
    return out / "ca.pem", out / "ca.key"


def make_identity(out: Path, name: str, sans: Sequence[str], *, days: int = 825) -> Path:
    """Write ``out/<name>.key`` and ``out/<name>.pem`` (CN = ``name``, signed by
    ``out/ca.pem``) valid for the names / addresses ``sans``; return the certificate path.

    ``days``: validity in days. Raises CertError when openssl fails.
    """
    if not name or any(c in name for c in "/\\ =,"):
        raise CertError(f"identity name {name!r} must be a plain word")
    ext = out / f"{name}.ext"
    alt = ",".join(san_entry(s) for s in dict.fromkeys([name, *sans]))
    ext.write_text(
        "basicConstraints=critical,CA:FALSE\n"
        "keyUsage=critical,digitalSignature\n"
        "extendedKeyUsage=serverAuth,clientAuth\n"
        f"subjectAltName={alt}\n",
        encoding="utf-8",
    )
    try:
        _openssl(
            "req", "-new", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
            "-nodes", "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={name}",
            cwd=out,
        )  # fmt: skip
        os.chmod(out / f"{name}.key", 0o600)
        _openssl(
            "x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
            "-CAcreateserial", "-out", f"{name}.pem", "-days", str(days), "-extfile", ext.name,
            cwd=out,
        )  # fmt: skip
    finally:
        for tmp in (ext, out / f"{name}.csr"):
            tmp.unlink(missing_ok=True)
    return out / f"{name}.pem"


def existing_identities(out: Path) -> list[str]:
    """Return the names of the identities whose certificate or key is in ``out`` (sorted;
    the CA not included)."""
    if not out.is_dir():
        return []
    names = {p.stem for p in out.iterdir() if p.suffix in (".pem", ".key") and p.stem != "ca"}
    return sorted(names)


def make_certs(
    out: Path,
    identities: Mapping[str, Sequence[str]] | None = None,
    *,
    days: int = 825,
    renew: Collection[str] = (),
) -> dict[str, Path]:
    """Make a CA in ``out`` unless one is there, then one certificate per identity (name ->
    its host names / addresses); return name -> .pem path (the CA as ``"ca"``).

    An existing CA (``ca.pem`` with ``ca.key``) is kept and signs the new identities. An
    identity whose ``<name>.pem`` or ``<name>.key`` exists is issued again only if it is
    in ``renew``; otherwise CertError names it and says how, and nothing is written.
    ``days``: validity of the identities. Raises CertError also for a CA certificate
    without its key (or the other way round) and when openssl fails.
    """
    wanted = dict(identities or DEFAULT_IDENTITIES)
    ca_pem, ca_key = out / "ca.pem", out / "ca.key"
    if ca_pem.is_file() != ca_key.is_file():
        have, lack = (ca_pem, ca_key) if ca_pem.is_file() else (ca_key, ca_pem)
        raise CertError(
            f"{have} is there but {lack.name} is not: the CA's certificate and key sign new"
            " identities together; put the missing file back (nothing was written)"
        )
    for name in wanted:
        if not name or any(c in name for c in "/\\ =,") or name == "ca":
            raise CertError(f"identity name {name!r} must be a plain word other than 'ca'")
    clash = [n for n in wanted if n not in renew and n in existing_identities(out)]
    if clash:
        listed = ", ".join(f"{n}.pem" for n in clash)
        raise CertError(
            f"{listed} already in {out}: kept, nothing was written. To add another identity"
            " give only it (--identity NAME:ADDR); to issue one again, with a new key, add"
            f" --renew {clash[0]} (its old certificate stays valid until it expires: for a"
            " stolen key make a new CA in an empty directory)"
        )
    out.mkdir(parents=True, exist_ok=True)
    if not ca_pem.is_file():
        make_ca(out)
    paths = {"ca": ca_pem}
    for name, sans in wanted.items():
        paths[name] = make_identity(out, name, sans, days=days)
    return paths
