"""`shiftfeel validate`: check a profile; exit 0 when valid, else one line per problem and exit 2."""

from __future__ import annotations

import argparse


def add_parser(sub, name: str) -> None:
    p = sub.add_parser(name, help="validate a profile file", description=__doc__)
    p.add_argument("profile", nargs="+", help="profile file(s) or library name(s)")


def run(args: argparse.Namespace) -> int:
    from physics.errors import ProfileError
    from profiles import check_stability, resolve_profile

    status = 0
    for ref in args.profile:
        try:
            profile = resolve_profile(ref)
            problems = check_stability(profile)
            if problems:
                raise ProfileError(problems)
        except ProfileError as e:
            for problem in e.problems:
                print(problem if problem.field.startswith(ref) else f"{ref}: {problem}")
            status = 2
            continue
        print(f"{ref}: valid ({profile.kind}, hash {profile.content_hash[:12]})")
    return status
