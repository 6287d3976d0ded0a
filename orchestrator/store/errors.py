"""The store's exceptions."""

from __future__ import annotations


class StoreError(Exception):
    """Something about the store itself (not the user's input) is wrong."""


class MissingObject(StoreError):
    """A digest that is not in ``objects/`` (never written, collected, or quarantined)."""

    def __init__(self, digest: str, what: str = "object"):
        self.digest = digest
        super().__init__(f"{what} {digest} is not in the store")


class CorruptObject(StoreError):
    """An object whose bytes no longer hash to its name; it has been moved to quarantine."""

    def __init__(self, digest: str, detail: str, quarantined: str | None):
        self.digest = digest
        self.quarantined = quarantined
        where = f"; moved to {quarantined}" if quarantined else ""
        super().__init__(f"object {digest} is corrupt ({detail}){where}")


class Fenced(StoreError):
    """A newer attempt of the same stage claimed its checkpoints: this attempt (an orphan of a lost
    node or a killed driver) must stop writing."""


class StoreNotShared(StoreError):
    """A node-local store was given to a multi-node cluster: other nodes could not see artifacts."""

