"""The contract between author and rig: the profile data model (`model`), its files (`files`), its validation
(`stability`), the stock library (`library`), the rig's states (`rig_state`) and, as the package `profiles.wire`,
the Zenoh protocol both sides speak. Author and runtime import these names from here (and `wire` as
`from profiles import wire`); the modules behind them are the package's own.
"""

from physics.errors import ProfileError as ProfileError
from physics.errors import UsageError as UsageError
from physics.errors import UserError as UserError
from physics.gears import GEAR_NAMES as GEAR_NAMES
from physics.gears import parse_shift as parse_shift

from .files import check_regular_file as check_regular_file
from .files import read_regular_file as read_regular_file
from .library import DEFAULT_PROFILE as DEFAULT_PROFILE
from .library import library_names as library_names
from .library import library_path as library_path
from .library import resolve_profile as resolve_profile
from .model import MAX_PROFILE_BYTES as MAX_PROFILE_BYTES
from .model import SCHEMA_VERSION as SCHEMA_VERSION
from .model import SECTION_SETS as SECTION_SETS
from .model import Profile as Profile
from .model import load_profile as load_profile
from .model import parse_profile as parse_profile
from .model import section_of as section_of
from .model import sync_geometry_problems as sync_geometry_problems
from .rig_state import RIG_STATES as RIG_STATES
from .rig_state import RigState as RigState
from .stability import check_stability as check_stability
from .stability import stiff_features as stiff_features
from .stability import validate as validate
