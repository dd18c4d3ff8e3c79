"""The model kinds by name: the one list of them.

Each entry holds what a kind's profiles, validation and user interface need without JAX (its parameter
set, whether it describes a physical design) and the module that implements it (`physics.kind.ModelKind`),
imported on first use: profiles and the command line read this registry without loading JAX.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import TYPE_CHECKING

from .behavioural_params import BEHAVIOURAL_PARAMS
from .params import ParamSet
from .physical_params import PHYSICAL_PARAMS

if TYPE_CHECKING:
    from .kind import ModelKind


@dataclass(frozen=True)
class KindEntry:
    """One model kind in the registry."""

    name: str
    params: ParamSet
    """The kind's parameter set (a profile's `parameters` section)."""
    module: str
    """The module that implements the kind: its `KIND` is the `ModelKind` (imports JAX)."""
    physical_design: bool
    """Whether the parameters describe a physical shift system (linkage, synchronizers, driveline) rather than a
    feel: synchronizer geometry and the model step's stability are checked, and a fit may recover a design."""

    def load(self) -> ModelKind:
        """The kind's implementation (imports its module, and JAX, on first use)."""
        return importlib.import_module(self.module).KIND


REGISTRY: dict[str, KindEntry] = {
    entry.name: entry
    for entry in (
        KindEntry("physical", PHYSICAL_PARAMS, "physics.physical_kind", physical_design=True),
        KindEntry("behavioural", BEHAVIOURAL_PARAMS, "physics.behavioural_kind", physical_design=False),
    )
}
KINDS = tuple(REGISTRY)
"""The kind names, in registry order (the shared-memory layout numbers the kinds by this order)."""
MODEL_PARAMS: dict[str, ParamSet] = {name: entry.params for name, entry in REGISTRY.items()}
"""Each kind's parameter set by kind name."""


def model_kind(name: str) -> ModelKind:
    """The implementation of the kind `name` (KeyError for an unknown kind)."""
    return REGISTRY[name].load()
