"""``seaservo certs``: make the CA and the identities of an installation, or add one."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HELP = (
    "Make a CA and the certificates of the tether's identities (vehicle, topside) with the"
    " openssl command line, or add identities to an existing CA: only the identities named"
    " are written (all of vehicle and topside when none is named); one that exists is"
    " refused unless --renew names it."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of ``seaservo certs``."""
    parser.add_argument("--out", required=True, help="directory for ca.pem and <name>.pem/.key")
    parser.add_argument(
        "--vehicle",
        action="append",
        metavar="ADDR",
        help="make the vehicle's identity, valid for this name or address on the tether"
        " (repeatable; 127.0.0.1 is added)",
    )
    parser.add_argument(
        "--topside",
        action="append",
        metavar="ADDR",
        help="make the topside's identity, valid for this name or address (repeatable)",
    )
    parser.add_argument(
        "--identity",
        action="append",
        default=[],
        metavar="NAME[:ADDR,...]",
        help="make another identity (e.g. a second topside laptop); it needs an ACL rule to act",
    )
    parser.add_argument(
        "--renew",
        action="append",
        default=[],
        metavar="NAME",
        help="issue NAME again (new key) although it exists (vehicle / topside: with the"
        " addresses given, else the defaults)",
    )
    parser.add_argument("--days", type=int, default=825, help="validity of the identities, days")


def requested_identities(args: argparse.Namespace) -> dict[str, list[str]]:
    """Return name -> names / addresses of the identities the options ask for: those named
    by --vehicle, --topside, --identity and --renew, or vehicle and topside with their
    default addresses when none is named. Raises ValueError for a --renew of an extra
    identity whose addresses are not given."""
    from seaservo.certs import DEFAULT_IDENTITIES

    out: dict[str, list[str]] = {}
    if args.vehicle:
        out["vehicle"] = [*args.vehicle, "127.0.0.1"]
    if args.topside:
        out["topside"] = [*args.topside, "127.0.0.1"]
    for spec in args.identity:
        name, _, addrs = spec.partition(":")
        out[name] = [a for a in addrs.split(",") if a]
    for name in args.renew:
        if name in out:
            continue
        if name not in DEFAULT_IDENTITIES:
            raise ValueError(f"--renew {name}: give its addresses too (--identity {name}:ADDR)")
        out[name] = list(DEFAULT_IDENTITIES[name][1:])
    if not out:
        out = {name: list(sans[1:]) for name, sans in DEFAULT_IDENTITIES.items()}
    return out


def run(args: argparse.Namespace) -> int:
    """Write the certificates; return 0, or 1 when refused or openssl fails."""
    from seaservo.certs import CertError, make_certs

    out = Path(args.out)
    had_ca = (out / "ca.pem").is_file()
    try:
        identities = requested_identities(args)
        paths = make_certs(out, identities, days=args.days, renew=set(args.renew))
    except (CertError, ValueError) as exc:
        print(f"seaservo certs: {exc}", file=sys.stderr)
        return 1
    print(f"ca: {paths.pop('ca')} ({'kept' if had_ca else 'made'})")
    for name, path in paths.items():
        print(f"{name}: {path} (made; valid for {', '.join(dict.fromkeys(identities[name]))})")
    hosts = [n for n in ("vehicle", "topside") if n in paths]
    copy = "; ".join(f"ca.pem + {n}.pem/.key to the {n} computer" for n in hosts)
    extra = [n for n in paths if n not in hosts]
    if extra:
        copy = "; ".join([*filter(None, [copy]), f"ca.pem + {extra[0]}.pem/.key to its host"])
        print(f"{', '.join(extra)}: heard over the tether only once an ACL rule names it")
    print(f"copy {copy}; keep {out}/ca.key offline")
    return 0
