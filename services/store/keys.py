"""API keys: random 32-byte tokens, stored as their sha256 (tokens are high-entropy, so no slow hash)."""
from __future__ import annotations

import hashlib
import os
import secrets
import time
from pathlib import Path

from sqlalchemy import select
from sqlalchemy.orm import Session

from services.store.models import ROLES, ApiKey, Lab

TOKEN_PREFIX = "rl_"


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def get_or_create_lab(session: Session, name: str) -> Lab:
    lab = session.scalar(select(Lab).where(Lab.name == name))
    if lab is None:
        lab = Lab(name=name)
        session.add(lab)
        session.flush()
    return lab


def create_key(session: Session, lab_name: str, role: str, name: str | None = None) -> tuple[str, ApiKey]:
    """A new key for `lab_name` (created if needed). Returns (token, row); the token is not stored."""
    if role not in ROLES:
        raise ValueError(f"role must be one of {ROLES}")
    lab = get_or_create_lab(session, lab_name)
    token = TOKEN_PREFIX + secrets.token_urlsafe(32)
    row = ApiKey(lab_id=lab.id, key_hash=hash_token(token), prefix=token[:10], role=role, name=name)
    session.add(row)
    session.flush()
    return token, row


def list_keys(session: Session) -> list[tuple[ApiKey, str]]:
    """Every key with its lab's name, oldest first."""
    return [(k, lab) for k, lab in session.execute(select(ApiKey, Lab.name).join(Lab, Lab.id == ApiKey.lab_id)
                                                   .order_by(ApiKey.id))]


def revoke_key(session: Session, key_id: int) -> ApiKey | None:
    """Mark key `key_id` revoked (kept, to recognise it in listings). None: no such key."""
    row = session.get(ApiKey, key_id)
    if row is not None:
        row.revoked = True
        session.flush()
    return row


# A file in the store whose change tells every API process to forget the keys it has cached: `reeflift keys
# revoke` touches it, so a revocation holds from the next request, whatever `auth_cache_seconds` says (an API
# process on another machine, with another store, still forgets within `auth_cache_seconds`).
REVOCATION_MARKER = "keys-revoked"


def mark_revocation(storage_dir: Path) -> None:
    storage_dir.mkdir(parents=True, exist_ok=True)
    marker = storage_dir / REVOCATION_MARKER
    fresh = storage_dir / f".{REVOCATION_MARKER}.{os.getpid()}"
    fresh.write_text(f"{time.time_ns()}\n")
    os.replace(fresh, marker)  # a new inode each time: seen as a change even within one mtime tick


def revocation_stamp(storage_dir: Path) -> int:
    """A number that changes whenever the marker is replaced; 0 when no key was ever revoked through the CLI.
    One stat() call."""
    try:
        st = os.stat(storage_dir / REVOCATION_MARKER)
    except FileNotFoundError:
        return 0
    return hash((st.st_ino, st.st_mtime_ns)) or 1
