"""A run's credentials on disk: one user and password per process, the router's dictionary and rules.

``scout run`` makes a fresh set for every run in its private folder;
``scout credentials`` makes one for a run across hosts, to be copied to
each host. Every file is created with mode 0600 in a folder of mode 0700
and handed to a process by its path, never on a command line:

- ``<user>.json``: ``{"user": ..., "password": ...}`` of one process;
- ``users.txt``: the router's usrpwd dictionary (``user:password`` lines);
- ``access.json``: the ``access_control`` (:func:`protocol.access.access_control`) of the world's
  router, or of the hub ``router-0``; ``access-router-N.json``: that of router N >= 1, which dials the hub;
- ``run.json``: the run id and the usernames (no secret).
"""

from __future__ import annotations

import json
import os
import secrets
import stat
from dataclasses import dataclass
from pathlib import Path

from protocol import access
from protocol.errors import ConfigError


@dataclass(frozen=True)
class CredentialSet:
    """The credential files of one run, in ``folder``."""

    folder: Path
    run: str
    users: tuple[str, ...]

    def file_of(self, user: str) -> Path:
        """The credentials file of ``user`` (ConfigError if the set has no such user)."""
        if user not in self.users:
            raise ConfigError(f"no credentials for {user!r} in {self.folder}", "credentials")
        return self.folder / f"{user}.json"

    @property
    def users_file(self) -> Path:
        return self.folder / "users.txt"

    @property
    def access_file(self) -> Path:
        """The rules of the world's router, or of the hub router ``router-0`` that the others dial."""
        return self.folder / "access.json"

    def access_file_of(self, router: str) -> Path:
        """The rules of a router: the hub's, or those of ``router-N`` (N >= 1, which dials the hub)."""
        return self.access_file if router == "router-0" else self.folder / f"access-{self.file_of(router).stem}.json"


def _write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)


def write_credentials(folder: Path, run: str, identities: list[access.Identity]) -> CredentialSet:
    """Make a password for every identity and write the run's credential files into ``folder`` (new or empty)."""
    folder = Path(folder)
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    if any(folder.iterdir()):
        raise ConfigError(f"{folder} is not empty: credentials go into a new folder", "credentials")
    os.chmod(folder, 0o700)
    passwords = {ident.user: secrets.token_urlsafe(24) for ident in identities}  # [A-Za-z0-9_-]: no ':'
    # A router's Zenoh id: 32 hex digits, never a leading 0 (Zenoh refuses one).
    zids = {ident.user: secrets.choice("123456789abcdef") + secrets.token_hex(16)[1:]
            for ident in identities if ident.role == "router"}
    for user, password in passwords.items():
        login = {"user": user, "password": password, **({"zid": zids[user]} if user in zids else {})}
        _write_private(folder / f"{user}.json", json.dumps(login))
    _write_private(folder / "users.txt", "".join(f"{u}:{p}\n" for u, p in passwords.items()))
    # The hub (router-0, and the world's router in a local run) authenticates who dials it; router N >= 1
    # dials the hub and knows it by its id (protocol.access.access_control).
    _write_private(folder / "access.json", json.dumps(access.access_control(run, identities), indent=1))
    hub = {u: z for u, z in zids.items() if u == "router-0"}
    for user in sorted(u for u in zids if u != "router-0"):
        _write_private(folder / f"access-{user}.json",
                       json.dumps(access.access_control(run, identities, hub), indent=1))
    _write_private(folder / "run.json", json.dumps({"run": run, "users": list(passwords)}))
    return CredentialSet(folder, run, tuple(passwords))


def load_credentials(folder: Path) -> CredentialSet:
    """The credential set written by :func:`write_credentials` in ``folder``."""
    folder = Path(folder)
    try:
        meta = json.loads((folder / "run.json").read_text())
        return CredentialSet(folder, str(meta["run"]), tuple(str(u) for u in meta["users"]))
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ConfigError(f"not a credentials folder ({e})", f"credentials {folder}") from None


def read_login(path: str | Path) -> tuple[str, str, str | None]:
    """``(user, password, zid)`` from a credentials file (``zid``: a router's fixed Zenoh id, else None);
    ConfigError if it is unreadable or open to others."""
    path = Path(path)
    try:
        mode = path.stat().st_mode
        data = json.loads(path.read_text())
        user, password, zid = data["user"], data["password"], data.get("zid")
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
        raise ConfigError(f"cannot read credentials ({e})", str(path)) from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ConfigError(f"credentials readable by others (mode {stat.S_IMODE(mode):o}): chmod 600", str(path))
    if not (isinstance(user, str) and isinstance(password, str) and user and password):
        raise ConfigError("credentials need a non-empty user and password", str(path))
    if zid is not None and not (isinstance(zid, str) and len(zid) == 32 and set(zid) <= set("0123456789abcdef")
                                and zid[0] != "0"):
        raise ConfigError(f"a router's zid is 32 hex digits, the first not 0, got {zid!r:.40}", str(path))
    return user, password, zid


__all__ = ["CredentialSet", "load_credentials", "read_login", "write_credentials"]
