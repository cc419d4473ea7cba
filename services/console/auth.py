"""Users, roles, password hashes and login sessions (pure apart from the store file's I/O).

Passwords are hashed with scrypt (stdlib `hashlib.scrypt`, memory-hard; per-user random salt)
and compared in constant time. A login gets a random 256-bit token, kept only in this process:
it expires after `idle_s` without use and after `max_s` in any case, and a restart logs
everyone out. Roles: a physiotherapist works at the beds (calibrate, start/stop a session,
patient pseudonym); a clinic admin may also change the sensor assignment.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import json
import os
import re
import secrets
import tempfile
from dataclasses import dataclass
from pathlib import Path

from schemas.errors import KinestreamError

PHYSIO = "physiotherapist"
ADMIN = "admin"
ROLES = (PHYSIO, ADMIN)
ROLE_LABELS = {PHYSIO: "physiotherapist", ADMIN: "clinic admin"}
# What each role may do (besides seeing everything).
PERMISSIONS: dict[str, frozenset[str]] = {
    PHYSIO: frozenset({"calibrate", "session", "patient", "reports"}),
    ADMIN: frozenset({"calibrate", "session", "patient", "reports", "assign"}),
}
_NAME_RE = re.compile(r"[A-Za-z0-9_.@-]{1,64}")
MIN_PASSWORD = 8
# scrypt cost: 16 MiB and ~50 ms per hash, the usual interactive-login setting.
_N, _R, _P = 2**14, 8, 1


class AuthError(KinestreamError):
    """A user name, role, password or user store file is not acceptable."""


def _b64(b: bytes) -> str:
    return base64.b64encode(b).decode()


def hash_password(password: str, *, salt: bytes | None = None) -> str:
    """`scrypt$N$r$p$<salt>$<hash>` (base64), for the user store."""
    salt = salt if salt is not None else secrets.token_bytes(16)
    dk = hashlib.scrypt(password.encode(), salt=salt, n=_N, r=_R, p=_P, dklen=32)
    return f"scrypt${_N}${_R}${_P}${_b64(salt)}${_b64(dk)}"


def verify_password(password: str, encoded: str) -> bool:
    try:
        algo, n, r, p, salt, want = encoded.split("$")
        if algo != "scrypt":
            return False
        dk = hashlib.scrypt(
            password.encode(),
            salt=base64.b64decode(salt),
            n=int(n),
            r=int(r),
            p=int(p),
            dklen=len(base64.b64decode(want)),
        )
    except (ValueError, TypeError):
        return False
    return hmac.compare_digest(dk, base64.b64decode(want))


# A hash to check against when the user does not exist, so that a wrong name takes as long as
# a wrong password (no probing for user names by timing).
_DUMMY = hash_password(secrets.token_hex(8))


@dataclass(frozen=True)
class User:
    name: str
    role: str

    def may(self, action: str) -> bool:
        return action in PERMISSIONS.get(self.role, frozenset())


class UserStore:
    """Users in a small JSON file: `{"users": [{"name", "role", "password"}]}`, mode 0600."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._users: dict[str, tuple[str, str]] = {}  # name -> (role, hash)
        self.reload()

    def reload(self) -> None:
        if not self.path.exists():
            self._users = {}
            return
        try:
            data = json.loads(self.path.read_text(encoding="utf-8"))
            users = {
                u["name"]: (u["role"], u["password"]) for u in data["users"] if u["role"] in ROLES
            }
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise AuthError(f"user store {self.path} is not readable: {err}") from None
        self._users = users

    def __len__(self) -> int:
        return len(self._users)

    def names(self) -> list[str]:
        return sorted(self._users)

    def add(self, name: str, password: str, *, role: str) -> User:
        """Add or replace a user and save the store."""
        if not _NAME_RE.fullmatch(name):
            raise AuthError(f"user name {name!r} must be 1-64 of A-Z a-z 0-9 _ . @ -")
        if role not in ROLES:
            raise AuthError(f"role {role!r}: one of {', '.join(ROLES)}")
        if len(password) < MIN_PASSWORD:
            raise AuthError(f"password too short: at least {MIN_PASSWORD} characters")
        self._users[name] = (role, hash_password(password))
        self._save()
        return User(name, role)

    def remove(self, name: str) -> None:
        if self._users.pop(name, None) is None:
            raise AuthError(f"no user {name!r}")
        self._save()

    def check(self, name: str, password: str) -> User | None:
        """The user if the password is right, else None (same cost either way)."""
        role, encoded = self._users.get(name, ("", _DUMMY))
        ok = verify_password(password, encoded)
        return User(name, role) if ok and role else None

    def _save(self) -> None:
        data = {
            "users": [{"name": n, "role": r, "password": h} for n, (r, h) in self._users.items()]
        }
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=self.path.parent, prefix=".users-")
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                json.dump(data, f, indent=1)
            os.chmod(tmp, 0o600)
            os.replace(tmp, self.path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise


@dataclass
class _Login:
    user: User
    created_s: float
    used_s: float


class Sessions:
    """Login tokens -> users; `now_s` is any monotonic clock (injected for tests)."""

    def __init__(self, *, idle_s: float, max_s: float) -> None:
        self.idle_s, self.max_s = idle_s, max_s
        self._logins: dict[str, _Login] = {}

    def create(self, user: User, *, now_s: float) -> str:
        self._expire(now_s)
        token = secrets.token_urlsafe(32)
        self._logins[token] = _Login(user, now_s, now_s)
        return token

    def get(self, token: str | None, *, now_s: float) -> User | None:
        """The user of a live token (its idle time starts again), None if unknown or expired."""
        login = self._logins.get(token or "")
        if login is None:
            return None
        if now_s - login.used_s > self.idle_s or now_s - login.created_s > self.max_s:
            del self._logins[token]
            return None
        login.used_s = now_s
        return login.user

    def drop(self, token: str | None) -> None:
        self._logins.pop(token or "", None)

    def _expire(self, now_s: float) -> None:
        for t in [
            t
            for t, x in self._logins.items()
            if now_s - x.used_s > self.idle_s or now_s - x.created_s > self.max_s
        ]:
            del self._logins[t]


class Throttle:
    """At most `attempts` failed logins per user name per `window_s`: guessing gets slow."""

    def __init__(self, *, attempts: int = 5, window_s: float = 60.0) -> None:
        self.attempts, self.window_s = attempts, window_s
        self._fails: dict[str, list[float]] = {}

    def blocked(self, name: str, *, now_s: float) -> bool:
        recent = [t for t in self._fails.get(name, []) if now_s - t < self.window_s]
        self._fails[name] = recent
        return len(recent) >= self.attempts

    def failed(self, name: str, *, now_s: float) -> None:
        self._fails.setdefault(name, []).append(now_s)

    def succeeded(self, name: str) -> None:
        self._fails.pop(name, None)
