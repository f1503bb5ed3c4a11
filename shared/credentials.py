"""Who may speak on a segment's routers: one Zenoh user/password per role, and where they live.

A credentials directory holds one file per role (shared/topics.py ROLES), named after the role,
each one line `role:password` (mode 0600, the username is the role), and `dictionary`: every line
together, which is the routers' Zenoh usrpwd dictionary file (the same format). The routers'
access control (shared/acl.py) matches sessions by username, so a process can do exactly what its
role may: `grains up` gives each router the dictionary and each process it starts its own role's
file; command-line tools present the `operator` file.

Where the directory is looked up, first hit wins:
  1. an explicit path (`grains up --credentials DIR`),
  2. $GRAINS_CREDENTIALS,
  3. ~/.config/grains/credentials/,
  4. sim profile only: a development directory, generated once per user at `grains up` time into
     ~/.local/state/grains/sim-roles/ (random passwords, mode 0600, never in the repo), so that
     `grains rake`, `grains status` and friends in another terminal find the operator's file.
The onboard and ground profiles never fall back to a generated default: a missing directory is an
error (`grains credentials init DIR` makes one; `grains credentials rotate ROLE` replaces a password).
A client tool also accepts a single `user:password` file (explicit or $GRAINS_CREDENTIALS).

Measured with eclipse-zenoh 1.10.2 (tests/integration/test_auth.py): a router with
`transport/auth/usrpwd/dictionary_file` refuses a client without credentials or with a wrong password
at `open()` (ZError "Unable to connect"), and a client that presents credentials is ALSO refused by a
router without auth; so credentials are passed to clients exactly when their router has a dictionary.
"""
from __future__ import annotations

import os
import secrets
from pathlib import Path

from shared.topics import ROLES
from shared.zenoh_config import Credentials

ENV_VAR = "GRAINS_CREDENTIALS"
USER_DIR = Path.home() / ".config" / "grains" / "credentials"
DEV_USER = "grains-dev"
STATE_DIR = Path(os.environ.get("GRAINS_STATE_DIR", Path.home() / ".local" / "state" / "grains"))
SIM_DEV_DIR = STATE_DIR / "sim-roles"
DICTIONARY = "dictionary"
CLIENT_ROLE = "operator"


class CredentialsError(Exception):
    """No usable credentials for a profile that requires authentication."""


def load(path: str | Path) -> Credentials:
    """Read `user:password` from a file."""
    text = Path(path).read_text(encoding="utf-8").strip().splitlines()
    if not text or ":" not in text[0]:
        raise CredentialsError(f"{path}: expected one line 'user:password'")
    user, _, password = text[0].partition(":")
    if not user or not password:
        raise CredentialsError(f"{path}: empty user or password")
    return Credentials(user, password)


def write(path: str | Path, creds: Credentials) -> Path:
    """Write a credentials (= dictionary) file readable by its owner only."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    os.fchmod(fd, 0o600)          # an existing file keeps its mode through O_CREAT
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(f"{creds.user}:{creds.password}\n")
    return path


def create_dev_default(run_dir: str | Path) -> Path:
    """A fresh development credentials file in `run_dir` (sim profile): random password per run."""
    return write(Path(run_dir) / "credentials", Credentials(DEV_USER, secrets.token_urlsafe(18)))


def role_file(directory: str | Path, role: str) -> Path:
    return Path(directory) / role


def write_dictionary(directory: str | Path) -> Path:
    """Rewrite the routers' dictionary from the role files of `directory`."""
    directory = Path(directory)
    lines = []
    for role in sorted(ROLES):
        if role_file(directory, role).is_file():
            c = load(role_file(directory, role))
            lines.append(f"{c.user}:{c.password}\n")
    path = directory / DICTIONARY
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    os.fchmod(fd, 0o600)          # an existing file keeps its mode through O_CREAT
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write("".join(lines))
    return path


def ensure_role_dir(directory: str | Path) -> Path:
    """A credentials directory with a file for every role (missing ones created, existing ones kept)
    and its dictionary rewritten from them."""
    directory = Path(directory)
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    for role in ROLES:
        path = role_file(directory, role)
        try:
            ok = load(path).user == role
        except (OSError, CredentialsError):
            ok = False
        if not ok:
            write(path, Credentials(role, secrets.token_urlsafe(18)))
    write_dictionary(directory)
    return directory


def rotate(directory: str | Path, role: str) -> Path:
    """A new password for `role` (its file and the dictionary). Routers read the dictionary when
    they start, so restart them and the role's process afterwards."""
    if role not in ROLES:
        raise CredentialsError(f"unknown role {role!r}; roles: {', '.join(ROLES)}")
    path = write(role_file(directory, role), Credentials(role, secrets.token_urlsafe(18)))
    write_dictionary(directory)
    return path


def check_role_dir(directory: str | Path) -> Path:
    """Fail early unless `directory` has a valid file per role and a dictionary."""
    directory = Path(directory)
    if not directory.is_dir():
        raise CredentialsError(f"{directory} is not a credentials directory (one file per role; "
                               f"`grains credentials init {directory}` makes one)")
    missing = [r for r in ROLES if not role_file(directory, r).is_file()]
    if missing or not (directory / DICTIONARY).is_file():
        raise CredentialsError(f"{directory}: missing {', '.join(missing) or DICTIONARY} "
                               f"(`grains credentials init {directory}` adds what is missing)")
    for role in ROLES:
        if load(role_file(directory, role)).user != role:
            raise CredentialsError(f"{role_file(directory, role)}: the user must be {role!r}")
    return directory


def find(explicit: str | Path | None = None) -> Path | None:
    """The configured credentials path (explicit, $GRAINS_CREDENTIALS, ~/.config), or None."""
    for candidate in (explicit, os.environ.get(ENV_VAR)):
        if candidate:
            if not Path(candidate).exists():
                raise CredentialsError(f"credentials {candidate} do not exist")
            return Path(candidate)
    return USER_DIR if USER_DIR.is_dir() else None


def resolve_for_profile(profile: str, explicit: str | Path | None = None) -> Path:
    """The credentials directory a profile with auth uses; generates the dev default for `sim` only."""
    found = find(explicit)
    if found is not None:
        return check_role_dir(found)
    if profile == "sim":
        return ensure_role_dir(SIM_DEV_DIR)
    raise CredentialsError(f"profile {profile!r} requires credentials: set ${ENV_VAR} or create {USER_DIR} "
                           f"(`grains credentials init DIR`: one file per role, mode 0600)")


def for_client(explicit: str | Path | None = None, role: str = CLIENT_ROLE) -> Credentials | None:
    """What a tool presents: the role's file of the configured directory (or a single configured
    `user:password` file), else the sim dev directory's if one exists, else None (no auth)."""
    found = find(explicit)
    if found is None and role_file(SIM_DEV_DIR, role).is_file():
        found = SIM_DEV_DIR
    if found is None:
        return None
    return load(role_file(found, role) if found.is_dir() else found)
