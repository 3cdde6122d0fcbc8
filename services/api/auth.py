"""API keys: generated once, shown once, stored as HMAC-SHA256 under the farm's secret."""

from __future__ import annotations

import hashlib
import hmac
import secrets
from dataclasses import dataclass

from sqlalchemy import select
from sqlalchemy.orm import Session

from services.db.models import OWNER_LENGTH, ApiKey, utcnow
from services.domain.text import control_character
from services.domain.vocabulary import Role

KEY_PREFIX = "lens_"
DISPLAY_PREFIX_LENGTH = 12


def hash_key(secret: str, key: str) -> str:
    """Hex HMAC-SHA256 of `key` under `secret` (what the database stores)."""
    return hmac.new(secret.encode(), key.encode(), hashlib.sha256).hexdigest()


@dataclass(frozen=True)
class NewKey:
    """A freshly created key: `token` is shown to the user once and never stored."""

    id: str
    name: str
    token: str
    owner: str
    role: Role


class BadOwner(ValueError):
    """An owner name that cannot be stored: empty, too long, or holding a control character."""


def check_owner(owner: str) -> str:
    """`owner` stripped; BadOwner naming the problem. The empty owner is no key's (services.db.models.NO_OWNER)."""
    owner = owner.strip()
    if not owner:
        raise BadOwner("owner: an owner is 1 to 200 printable characters; got an empty one")
    if len(owner) > OWNER_LENGTH:
        raise BadOwner(f"owner: an owner is at most {OWNER_LENGTH} characters; got {len(owner)}")
    found = control_character(owner)
    if found:
        raise BadOwner(f"owner: the owner holds the control character {found}")
    return owner


def create_key(session: Session, secret: str, name: str, owner: str | None = None,
               role: Role | str = Role.user) -> NewKey:
    """Create and store a key named `name` for `owner` (default: an owner named like the key) with `role`."""
    owner = check_owner(name if owner is None else owner)
    role = Role(role)
    token = KEY_PREFIX + secrets.token_urlsafe(32)
    row = ApiKey(name=name, prefix=token[:DISPLAY_PREFIX_LENGTH], key_hash=hash_key(secret, token), owner=owner,
                 role=role)
    session.add(row)
    session.flush()
    return NewKey(row.id, name, token, owner, role)


def find_key(session: Session, secret: str, token: str) -> ApiKey | None:
    """The active key whose token is `token`, or None. Candidates are the keys with the token's display prefix;
    each stored HMAC is compared with the token's in constant time (`hmac.compare_digest`), so the answer time
    says nothing about how close a guess came."""
    digest = hash_key(secret, token)
    candidates = session.scalars(select(ApiKey).where(ApiKey.prefix == token[:DISPLAY_PREFIX_LENGTH])).all()
    matches = [row for row in candidates if hmac.compare_digest(row.key_hash, digest)]
    if not matches or matches[0].revoked_at is not None:
        return None
    return matches[0]


def revoke_key(session: Session, key_id: str) -> bool:
    """Revoke the key `key_id`; False when there is no such active key."""
    row = session.get(ApiKey, key_id)
    if row is None or row.revoked_at is not None:
        return False
    row.revoked_at = utcnow()
    return True


def list_keys(session: Session) -> list[ApiKey]:
    return list(session.scalars(select(ApiKey).order_by(ApiKey.created_at)))
