"""The author's side of Zenoh: push profiles, change live parameters, list rigs, record telemetry, e-stop.

Speaks the contract of `profiles.wire` only; it never imports the runtime. The client and its queries are in
`client`, what they return and how it is reported in `results`, the telemetry files in `recording`, the local
check of live parameters in `updates`, and the command-line options of the rig commands in `arguments`.

```python
with RigClient.open(wire.zenoh_config(connect=["tcp/192.168.1.20:7447"])) as client:
    for reply in client.push(profiles.resolve_profile("fwd-midsize"), rig="*").replies:
        print(reply)
```
"""

from .arguments import add_client_arguments as add_client_arguments
from .arguments import client_from_args as client_from_args
from .client import RigClient as RigClient
from .client import is_zenoh_timeout as is_zenoh_timeout
from .recording import write_telemetry as write_telemetry
from .results import PushResult as PushResult
from .results import RigInfo as RigInfo
from .results import report_lines as report_lines
from .updates import check_updates as check_updates
