"""Tenancy: who a request acts for (`Principal`), and the scoped queries every route reads scenes and jobs with.

Every scene and job belongs to an owner (`scenes.owner`, `jobs.owner`), the owner of the API key that created
it; several keys may share one owner. A `user` key sees its owner's records only, an `admin` key every owner's.
Another owner's id is answered exactly like an id that does not exist (404, or the 422 `not_found` of a body
reference), so ids do not leak. Routes never filter by owner by hand: they go through `scoped` (lists, counts),
`owned` / `is_visible` (one record by id), `Prebuilt` (a hot path's statement built once) and `owned_store_key`
(object-store keys named in a request or a download).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TypeVar

from sqlalchemy import Select, bindparam, select
from sqlalchemy.orm import Session

from services.db import Job, Scene
from services.domain.vocabulary import Role
from services.storage.keys import JOBS, SCENES

Owned = TypeVar("Owned", Job, Scene)


@dataclass(frozen=True)
class Principal:
    """The API key a request came with, once checked against the job store, and the owner it acts for."""

    key_id: str
    """`api_keys.id` of the key (jobs and scenes record it beside their owner)."""
    key_name: str
    """The key's name, as given to `lens admin create-key`."""
    owner: str
    """The owner the key belongs to: what the request creates is this owner's."""
    role: Role
    """`user` (sees its owner's records) or `admin` (sees every owner's)."""

    @property
    def is_admin(self) -> bool:
        return self.role == Role.admin


def scoped(query: Select, model: type[Job] | type[Scene], principal: Principal) -> Select:
    """`query` limited to the principal's own rows of `model` (unchanged for an admin)."""
    return query if principal.is_admin else query.where(model.owner == principal.owner)


class Prebuilt:
    """A statement built once for a hot path, and its owner-scoped twin: `statement(principal)` gives the one for
    the principal and the parameters it binds (`owner`, for a user key)."""

    def __init__(self, query: Select, model: type[Job] | type[Scene]) -> None:
        self.everyone = query
        self.own = query.where(model.owner == bindparam("owner"))

    def statement(self, principal: Principal) -> tuple[Select, dict[str, str]]:
        return (self.everyone, {}) if principal.is_admin else (self.own, {"owner": principal.owner})


def owned(session: Session, model: type[Owned], ident: str, principal: Principal,
          with_for_update: bool = False) -> Owned | None:
    """The `model` row `ident` when the principal may see it, else None (missing and foreign look the same)."""
    query = scoped(select(model).where(model.id == ident), model, principal)
    if with_for_update:
        query = query.with_for_update()
    return session.scalar(query)


def is_visible(session: Session, model: type[Job] | type[Scene], ident: str, principal: Principal) -> bool:
    """Whether the `model` row `ident` exists and the principal may see it (one indexed lookup, no ORM load)."""
    return session.scalar(scoped(select(model.id).where(model.id == ident), model, principal)) is not None


def owned_store_key(session: Session, key: str, principal: Principal) -> bool:
    """Whether the principal may read the object-store key `key`: one under `jobs/{id}/` or `scenes/{id}/` only
    when that job or scene is the principal's; any other key (objects an operator placed in the store to be shared,
    e.g. scene archives registered by URI) is readable by every key."""
    top, _, rest = key.partition("/")
    ident = rest.partition("/")[0]
    model = {JOBS: Job, SCENES: Scene}.get(top)
    if model is None:
        return True
    return bool(ident) and is_visible(session, model, ident, principal)
