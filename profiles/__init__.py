"""The contract between author and rig: the profile data model, files, validation and the stock library."""

from physics.errors import ProfileError as ProfileError
from physics.errors import UsageError as UsageError
from physics.errors import UserError as UserError
from physics.gears import GEAR_NAMES as GEAR_NAMES
from physics.gears import parse_shift as parse_shift

from .library import DEFAULT_PROFILE as DEFAULT_PROFILE
from .library import library_names as library_names
from .library import library_path as library_path
from .library import resolve_profile as resolve_profile
from .model import SCHEMA_VERSION as SCHEMA_VERSION
from .model import Profile as Profile
from .model import load_profile as load_profile
from .model import parse_profile as parse_profile
from .model import section_of as section_of
