"""``LabelSpec``: the names and kinds of a label vector, shared by the model, the training data and the export
readers (no PyTorch here, so reading labels and exports works without the ``[splat]`` extra)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class LabelSpec:
    """Names and kinds of a label vector (already normalised: linear dims about [0, 1], periodic period 1)."""

    names: tuple[str, ...]
    periodic: tuple[bool, ...]

    @property
    def dim(self) -> int:
        return len(self.names)

    def to_dict(self) -> dict:
        return {"names": list(self.names), "periodic": list(self.periodic)}

    @classmethod
    def from_dict(cls, d: dict) -> LabelSpec:
        return cls(tuple(d["names"]), tuple(bool(p) for p in d["periodic"]))
