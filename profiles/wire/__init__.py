"""The Zenoh contract between author and rig: keys, payloads, replies, status, telemetry, configuration.

The author side (`author/rig_client/`) and the rig side (`runtime/zenoh_rig.py`) never import each other;
everything both must agree on is defined here, once: the key space (`keys`), what an author sends (`requests`)
and what a rig answers (`replies`), the rig's status (`status`), the telemetry records (`telemetry`) and the
Zenoh configuration with its command-line options (`config`). Payload sizes are checked before anything is
parsed (`MAX_*_BYTES`, `payload`), and a rig's session drops any message over `MAX_RIG_MESSAGE_BYTES` before a
callback sees it (`zenoh_config(max_message_bytes=...)`).
"""

from physics.errors import WireError as WireError

from ..model import MAX_PROFILE_BYTES as MAX_PROFILE_BYTES
from ..rig_state import RIG_STATES as RIG_STATES
from .config import DEFAULT_ENDPOINT as DEFAULT_ENDPOINT
from .config import MAX_RIG_MESSAGE_BYTES as MAX_RIG_MESSAGE_BYTES
from .config import add_zenoh_arguments as add_zenoh_arguments
from .config import config_from_args as config_from_args
from .config import configured_endpoints as configured_endpoints
from .config import open_rig_warning as open_rig_warning
from .config import open_session as open_session
from .config import zenoh_config as zenoh_config
from .keys import ACTIVE_PARAMETER as ACTIVE_PARAMETER
from .keys import DEFAULT_PREFIX as DEFAULT_PREFIX
from .keys import Keys as Keys
from .keys import check_prefix as check_prefix
from .keys import check_rig_id as check_rig_id
from .payload import printable as printable
from .replies import MAX_REPLY_BYTES as MAX_REPLY_BYTES
from .replies import Ack as Ack
from .replies import Rejection as Rejection
from .replies import check_replier as check_replier
from .replies import decode_reply as decode_reply
from .requests import MAX_ESTOP_BYTES as MAX_ESTOP_BYTES
from .requests import MAX_PARAMS as MAX_PARAMS
from .requests import MAX_PARAMS_BYTES as MAX_PARAMS_BYTES
from .requests import encode_estop as encode_estop
from .requests import encode_params as encode_params
from .requests import encode_profile as encode_profile
from .requests import parse_estop as parse_estop
from .requests import parse_params_payload as parse_params_payload
from .requests import parse_profile_payload as parse_profile_payload
from .status import ActiveProfile as ActiveProfile
from .status import Status as Status
from .telemetry import MAX_TELEMETRY_RECORDS as MAX_TELEMETRY_RECORDS
from .telemetry import TELEMETRY_DTYPE as TELEMETRY_DTYPE
from .telemetry import TELEMETRY_FIELDS as TELEMETRY_FIELDS
from .telemetry import TELEMETRY_HEADER_DTYPE as TELEMETRY_HEADER_DTYPE
from .telemetry import TELEMETRY_SCHEMA as TELEMETRY_SCHEMA
from .telemetry import count_lost as count_lost
from .telemetry import decode_telemetry as decode_telemetry
from .telemetry import empty_telemetry as empty_telemetry
from .telemetry import encode_telemetry as encode_telemetry
