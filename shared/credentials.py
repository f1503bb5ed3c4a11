"""Who may speak on a segment's router: where the Zenoh user/password lives, and the dev default.

A credentials file holds one line `user:password` (mode 0600). Zenoh's router dictionary file has
the same format (one `user:password` per line), so a single file serves both sides: the router gets
it as `--dictionary-file`, every client of that router as `--credentials`.

Where it is looked up, first hit wins:
  1. an explicit path (`grains up --credentials FILE`),
  2. $GRAINS_CREDENTIALS,
  3. ~/.config/grains/credentials,
  4. sim profile only: a development default, generated once per user at `grains up` time into
     ~/.local/state/grains/sim-credentials (random password, mode 0600, never in the repo), so that
     `grains rake`, `grains status` and friends in another terminal find it without being told.
The onboard and ground profiles never fall back to a generated default: a missing file is an error.

Measured with eclipse-zenoh 1.10.2 (tests/integration/test_auth.py): a router with
`transport/auth/usrpwd/dictionary_file` refuses a client without credentials or with a wrong password
at `open()` (ZError "Unable to connect"), and a client that presents credentials is ALSO refused by a
router without auth; so credentials are passed to clients exactly when their router has a dictionary.
"""
from __future__ import annotations

import os
import secrets
from pathlib import Path

from shared.zenoh_config import Credentials

ENV_VAR = "GRAINS_CREDENTIALS"
USER_FILE = Path.home() / ".config" / "grains" / "credentials"
DEV_USER = "grains-dev"
STATE_DIR = Path(os.environ.get("GRAINS_STATE_DIR", Path.home() / ".local" / "state" / "grains"))
SIM_DEV_FILE = STATE_DIR / "sim-credentials"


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
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(f"{creds.user}:{creds.password}\n")
    return path


def create_dev_default(run_dir: str | Path) -> Path:
    """A fresh development credentials file in `run_dir` (sim profile): random password per run."""
    return write(Path(run_dir) / "credentials", Credentials(DEV_USER, secrets.token_urlsafe(18)))


def ensure_sim_dev_file() -> Path:
    """The sim profile's development credentials, created on first use and then reused."""
    if SIM_DEV_FILE.is_file():
        try:
            load(SIM_DEV_FILE)
            return SIM_DEV_FILE
        except CredentialsError:
            pass
    return write(SIM_DEV_FILE, Credentials(DEV_USER, secrets.token_urlsafe(18)))


def find(explicit: str | Path | None = None) -> Path | None:
    """The configured credentials file (explicit, $GRAINS_CREDENTIALS, ~/.config), or None."""
    for candidate in (explicit, os.environ.get(ENV_VAR)):
        if candidate:
            if not Path(candidate).is_file():
                raise CredentialsError(f"credentials file {candidate} does not exist")
            return Path(candidate)
    return USER_FILE if USER_FILE.is_file() else None


def resolve_for_profile(profile: str, run_dir: str | Path, explicit: str | Path | None = None) -> Path:
    """The credentials file a profile with auth uses; generates the dev default for `sim` only."""
    found = find(explicit)
    if found is not None:
        load(found)   # fail early on a malformed file
        return found
    if profile == "sim":
        return ensure_sim_dev_file()
    raise CredentialsError(f"profile {profile!r} requires credentials: set ${ENV_VAR} or create {USER_FILE} "
                           f"(one line 'user:password', mode 0600)")


def for_client(explicit: str | Path | None = None) -> Credentials | None:
    """What a CLI client presents: the configured credentials, else the sim dev default if one
    exists, else None (router without auth)."""
    found = find(explicit)
    if found is None and SIM_DEV_FILE.is_file():
        found = SIM_DEV_FILE
    return load(found) if found is not None else None
