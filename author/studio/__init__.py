"""The authoring studio: a viser web UI for profiles, simulations, fits and rigs (`shiftfeel author`)."""

from .app import Studio as Studio
from .session import ClientSession as ClientSession
from .simulation import SimResult as SimResult
from .simulation import SimSettings as SimSettings
