"""What went wrong in a result, in words a user can act on."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Problem:
    """One reason a result should not be trusted as it stands."""

    kind: str  # stable snake_case identifier, documented in docs/model.md
    message: str

    def to_json(self) -> dict[str, str]:
        return {"kind": self.kind, "message": self.message}
