"""The model kinds and their parameter sets: the one place that lists them."""

from __future__ import annotations

from .behavioural_params import BEHAVIOURAL_PARAMS
from .params import ParamSet
from .physical_params import PHYSICAL_PARAMS

MODEL_PARAMS: dict[str, ParamSet] = {"physical": PHYSICAL_PARAMS, "behavioural": BEHAVIOURAL_PARAMS}
KINDS = tuple(MODEL_PARAMS)
