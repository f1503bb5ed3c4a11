"""`grains credentials init|rotate|list`: the per-role credentials directory (shared/credentials.py).

  grains credentials init [DIR]          a file per role (missing ones created), the routers' dictionary
  grains credentials rotate ROLE [DIR]   a new password for ROLE; then restart the routers and ROLE's process
  grains credentials list [DIR]          roles, files, modes (never the passwords)
DIR defaults to $GRAINS_CREDENTIALS, else ~/.config/grains/credentials/, else (sim) the dev directory.
"""
from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("credentials", help="per-role router credentials: init, rotate, list")
    csub = p.add_subparsers(dest="action", required=True)
    i = csub.add_parser("init", help="create the missing role files and the routers' dictionary")
    i.add_argument("dir", nargs="?", default=None)
    r = csub.add_parser("rotate", help="a new password for one role")
    r.add_argument("role")
    r.add_argument("dir", nargs="?", default=None)
    ls = csub.add_parser("list", help="roles and their files")
    ls.add_argument("dir", nargs="?", default=None)
    p.set_defaults(func=run)


def _directory(explicit):
    from pathlib import Path

    from shared import credentials

    if explicit:
        return Path(explicit)
    found = credentials.find(None)
    return found if found is not None else credentials.SIM_DEV_DIR


def run(args) -> int:
    import os
    import stat

    from services.tools.cli.errors import CliError
    from shared import credentials
    from shared.topics import ROLES

    try:
        directory = _directory(args.dir)
        if args.action == "init":
            credentials.ensure_role_dir(directory)
            print(f"{directory}: {len(ROLES)} roles, dictionary {directory / credentials.DICTIONARY}")
        elif args.action == "rotate":
            credentials.check_role_dir(directory)
            path = credentials.rotate(directory, args.role)
            print(f"{path}: new password; restart the routers (they read {credentials.DICTIONARY} at start) "
                  f"and the {args.role} process")
        else:
            for role, segments in ROLES.items():
                path = credentials.role_file(directory, role)
                mode = oct(stat.S_IMODE(os.stat(path).st_mode)) if path.is_file() else "missing"
                print(f"{role:18s} {'+'.join(segments):13s} {mode:8s} {path}")
    except (credentials.CredentialsError, OSError) as exc:
        raise CliError(str(exc)) from None
    return 0
