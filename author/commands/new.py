"""`shiftfeel new behavioural|physical --from NAME -o FILE`: start a profile from a library entry."""

from __future__ import annotations

import argparse

from physics import KINDS
from physics.errors import UsageError


def add_parser(sub, name: str) -> None:
    p = sub.add_parser(name, help="start a new profile from a library entry", description=__doc__)
    p.add_argument("kind", choices=sorted(KINDS), help="kind of the new profile")
    p.add_argument("--from", dest="source", required=True, metavar="NAME", help="library name or profile file")
    p.add_argument("-o", "--out", required=True, metavar="FILE", help="where to write the new profile (.json)")
    p.add_argument("--id", help="id of the new profile (default: the file name)")
    p.add_argument("--name", help="display name of the new profile")
    p.add_argument("--force", action="store_true", help="overwrite FILE if it exists")


def run(args: argparse.Namespace) -> int:
    from author.setargs import check_output_path, load_profile_arg, write_error

    out = check_output_path(args.out, "-o", (".json",))
    if out.exists() and not args.force:
        raise UsageError(f"-o {args.out}: exists (use --force to overwrite)")
    source = load_profile_arg(args.source)
    if source.kind != args.kind:
        raise UsageError(f"--from {args.source}: is a {source.kind} profile, not {args.kind}")
    new_id = args.id or out.stem.lower()
    profile = source.renamed(new_id, args.name or f"{source.name} (copy)", source.description)
    from profiles import parse_profile

    parse_profile(profile.to_dict())  # the id and name are checked like any file
    try:
        out.write_text(profile.to_json())
    except OSError as e:
        raise write_error(out, "-o", e) from None
    print(f"wrote {out} ({profile.kind}, from {source.id}, hash {profile.content_hash[:12]})")
    return 0
