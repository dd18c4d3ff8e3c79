"""physics: every model that turns lever motion into force, and the parameter sets that describe them.

The ground floor of shiftfeel: the physical shift model and the behavioural feel model (the model kinds,
one interface `ModelKind`, listed by name in `REGISTRY`), the H-gate, manoeuvres, metrics, the offline
simulation and the rig's renderer, all in float64 JAX; it imports nothing of profiles, author or runtime.
This face holds what needs no JAX: the parameter sets, the gear names and the kinds' registry, so that
profiles and the command line start without loading it. The modules that compute import JAX (and set it
up, `physics.jaxconfig`) and are imported by their module path: `physics.simulate` (offline shifts),
`physics.render` (the rig's compiled tick), `physics.batch`, `physics.smooth_metrics`, `physics.metrics`,
`physics.stability`, `physics.maneuvers`, `physics.gate`. The exception tree is `physics.errors`.
"""

from .behavioural_params import BEHAVIOURAL_PARAMS as BEHAVIOURAL_PARAMS
from .gate_params import GATE_LAYOUTS as GATE_LAYOUTS
from .gate_params import GATE_PARAMS as GATE_PARAMS
from .gate_params import LAYOUT_NAMES as LAYOUT_NAMES
from .gears import GEAR_NAMES as GEAR_NAMES
from .gears import GEARS as GEARS
from .gears import REVERSE as REVERSE
from .gears import gear_code as gear_code
from .kind import ModelKind as ModelKind
from .operating_params import LIMITS_PARAMS as LIMITS_PARAMS
from .operating_params import OPERATING_PARAMS as OPERATING_PARAMS
from .params import ParamSet as ParamSet
from .params import ParamSpec as ParamSpec
from .params import check_value as check_value
from .physical_params import PHYSICAL_PARAMS as PHYSICAL_PARAMS
from .registry import KINDS as KINDS
from .registry import MODEL_PARAMS as MODEL_PARAMS
from .registry import REGISTRY as REGISTRY
from .registry import KindEntry as KindEntry
from .registry import model_kind as model_kind
