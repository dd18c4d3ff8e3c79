"""The registry of model kinds: each entry loads an implementation of the one interface that fits it."""

from __future__ import annotations

import pytest

from physics import KINDS, REGISTRY, ModelKind, model_kind


@pytest.mark.parametrize("name", KINDS)
def test_each_entry_loads_its_kind(name):
    entry = REGISTRY[name]
    kind = entry.load()
    assert isinstance(kind, ModelKind) and entry.name == name and model_kind(name) is kind
    assert kind.knob_mass_param in entry.params.names
    assert len(set(kind.signal_names)) == len(kind.signal_names)
    assert len(set(kind.rig_signal_names)) == len(kind.rig_signal_names)


def test_an_unknown_kind_is_a_key_error():
    with pytest.raises(KeyError):
        model_kind("hydraulic")
