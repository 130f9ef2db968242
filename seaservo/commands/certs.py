"""``seaservo certs``: make the CA and the vehicle / topside identities of an installation."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = (
    "Make a CA and the certificates of the tether's identities (vehicle, topside) with the"
    " openssl command line; an existing CA in --out is kept and signs the new ones."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of ``seaservo certs``."""
    parser.add_argument("--out", required=True, help="directory for ca.pem and <name>.pem/.key")
    parser.add_argument(
        "--vehicle",
        action="append",
        metavar="ADDR",
        help="a name or address of the vehicle on the tether (repeatable; default 192.168.2.2)",
    )
    parser.add_argument(
        "--topside",
        action="append",
        metavar="ADDR",
        help="a name or address of the topside computer (repeatable; default 192.168.2.1)",
    )
    parser.add_argument(
        "--identity",
        action="append",
        default=[],
        metavar="NAME[:ADDR,...]",
        help="an extra identity (e.g. a second topside laptop); it needs an ACL rule to act",
    )
    parser.add_argument("--days", type=int, default=825, help="validity of the identities")


def run(args: argparse.Namespace) -> int:
    """Write the certificates; return 0, or 1 when openssl fails."""
    from seaservo.certs import DEFAULT_IDENTITIES, CertError, make_certs

    identities = {
        "vehicle": [*(args.vehicle or DEFAULT_IDENTITIES["vehicle"][1:2]), "127.0.0.1"],
        "topside": [*(args.topside or DEFAULT_IDENTITIES["topside"][1:2]), "127.0.0.1"],
    }
    for spec in args.identity:
        name, _, addrs = spec.partition(":")
        identities[name] = [a for a in addrs.split(",") if a]
    out = Path(args.out)
    try:
        paths = make_certs(out, identities, days=args.days)
    except CertError as exc:
        print(f"seaservo certs: {exc}")
        return 1
    for name, path in paths.items():
        print(f"{name}: {path}")
    print(
        "copy ca.pem + vehicle.pem/.key to the vehicle, ca.pem + topside.pem/.key to the"
        f" topside computer; keep {out}/ca.key offline"
    )
    return 0
