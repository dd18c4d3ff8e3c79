"""Batched studies on a Ray cluster (`shiftfeel study ... --ray ADDRESS`): the study's chunks as Ray tasks.

The study is split exactly as a local run splits it (`physics.batch.chunk_for`, the same chunk size for the
same study), so each lane runs the same compiled program on a worker as it does here and the result equals
the local one. A task carries `TASK_CHUNKS` chunks (inputs made here, one task at a time, so the driver holds
only the tasks in flight); the results are gathered in order with a progress bar.

- A worker that dies mid-task (killed, out of memory, its node lost) is retried by Ray, up to `TASK_RETRIES`
  times, on any worker; the study completes.
- Ctrl-C cancels the outstanding tasks and says how many had finished.
- `ADDRESS` is `HOST:PORT` of a running head (`ray start --head --port 6379`), or `local`: a cluster of this
  machine's CPUs started for the study and stopped after it. An address that does not answer is one error
  line, exit 1.

Ray is the optional extra `pip install 'shiftfeel[cluster]'`; every node needs shiftfeel installed.
"""

from __future__ import annotations

import os
import socket
import warnings
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from physics.errors import ClusterError, StudyCancelled

if TYPE_CHECKING:
    from .studies import BatchStudy

TASK_CHUNKS = 4  # engine chunks per Ray task: ~0.5-2 s of work on a CPU, enough to hide a task's overhead
TASK_RETRIES = 3  # a task whose worker dies is run again, up to this many times
IN_FLIGHT_PER_CPU = 2  # tasks submitted ahead per cluster CPU (the driver holds only their inputs)
CONNECT_TIMEOUT_S = 5.0


def _ray():
    try:
        import ray
    except ImportError:
        raise ClusterError("--ray: Ray is not installed (pip install 'shiftfeel[cluster]')") from None
    return ray


def _split_address(address: str) -> tuple[str, int]:
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ClusterError(f"--ray {address}: expected HOST:PORT of a Ray head (e.g. 10.0.0.5:6379) or local")
    return host.strip("[]"), int(port)


def check_address(address: str) -> None:
    """Fail early, in one line, when `address` is neither `local` nor a reachable `HOST:PORT` (before any JAX work)."""
    if address != "local":
        _check_reachable(address)


def _check_reachable(address: str) -> None:
    host, port = _split_address(address)
    try:
        with socket.create_connection((host, port), timeout=CONNECT_TIMEOUT_S):
            pass
    except OSError as e:
        reason = e.strerror or type(e).__name__
        raise ClusterError(f"--ray {address}: no Ray cluster answers at {host}:{port} ({reason})") from None


class Cluster:
    """A connection to a Ray cluster for the duration of a `with` block (a `local` one is started and stopped)."""

    def __init__(self, address: str, *, num_cpus: int | None = None):
        self.address = address
        self.num_cpus = num_cpus

    def __enter__(self) -> Cluster:
        ray = _ray()
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        quiet = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
        try:
            # Ray starts its processes by fork + exec, which JAX's fork warning does not concern.
            warnings.filterwarnings("ignore", message="os.fork", category=RuntimeWarning)
            if self.address == "local":
                cpus = self.num_cpus or len(os.sched_getaffinity(0))
                ray.init(num_cpus=cpus, namespace="shiftfeel", **quiet)
            else:
                _check_reachable(self.address)
                host, _ = _split_address(self.address)
                extra = {"_node_ip_address": host} if host in ("127.0.0.1", "localhost") else {}
                ray.init(address=self.address, namespace="shiftfeel", **quiet, **extra)
        except ClusterError:
            raise
        except Exception as e:  # Ray's own errors on connect: one line
            first = (str(e).strip().splitlines() or [type(e).__name__])[0]
            raise ClusterError(f"--ray {self.address}: cannot join the cluster ({first})") from None
        return self

    def __exit__(self, *exc) -> None:
        _ray().shutdown()

    def cpus(self) -> int:
        return max(1, int(_ray().cluster_resources().get("CPU", 1)))


def _run_task(kind, gate, maneuver, n_steps, dt, chunk, pieces):
    """On a worker: the metrics of each chunk of `pieces` (a list of `physics.batch.Lanes`)."""
    from physics import batch  # sets up JAX (float64, the loop flags) before its first computation

    return [batch.run_chunk(kind, gate, maneuver, n_steps, dt, lanes, chunk) for lanes in pieces]


def run_study_on_ray(
    study: BatchStudy,
    address: str,
    *,
    progress: bool = True,
    on_task: Callable[[int, int], None] | None = None,
) -> dict[str, np.ndarray]:
    """`physics.metrics` of every run of `study` on the Ray cluster at `address`: metric -> (N,), in run order.

    Raises `StudyCancelled` on Ctrl-C (after cancelling the outstanding tasks)."""
    import numpy as np

    from physics import batch as engine
    from physics.errors import StudyError
    from physics.metrics import METRIC_KEYS

    from .progress import progress_bar

    chunk = engine.chunk_for(study.total)
    bounds = engine.chunk_bounds(study.total, chunk)
    tasks = [bounds[i : i + TASK_CHUNKS] for i in range(0, len(bounds), TASK_CHUNKS)]
    gate = {k: np.asarray(v) for k, v in study.gate.items()}
    out = {k: np.full(study.total, np.nan) for k in METRIC_KEYS}
    with Cluster(address) as cluster:
        ray = _ray()
        remote = ray.remote(num_cpus=1, max_retries=TASK_RETRIES, retry_exceptions=False)(_run_task)
        window = IN_FLIGHT_PER_CPU * cluster.cpus()
        refs: dict = {}
        finished = 0
        bar = progress_bar(study.total, f"{study.desc} (ray)", progress)
        todo = iter(range(len(tasks)))

        def submit(i: int) -> None:
            pieces = [study.lanes_of(s, e) for s, e in tasks[i]]
            refs[remote.remote(study.kind, gate, study.maneuver, study.n_steps, study.dt, chunk, pieces)] = i

        try:
            for i in todo:
                submit(i)
                if len(refs) >= window:
                    break
            while refs:
                ready, _ = ray.wait(list(refs), num_returns=1)
                for ref in ready:
                    i = refs.pop(ref)
                    for (s, e), m in zip(tasks[i], ray.get(ref), strict=True):
                        for k in out:
                            out[k][s:e] = m[k]
                        bar.update(e - s)
                    finished += 1
                    if on_task is not None:
                        on_task(finished, len(tasks))
                    nxt = next(todo, None)
                    if nxt is not None:
                        submit(nxt)
        except KeyboardInterrupt:
            for ref in refs:
                ray.cancel(ref, force=True)
            raise StudyCancelled(finished, len(tasks), len(refs)) from None
        except ray.exceptions.RayError as e:
            first = (str(e).strip().splitlines() or [type(e).__name__])[0]
            raise StudyError(f"--ray {address}: the study failed on the cluster ({first})") from None
        finally:
            bar.close()
    return out


def _sensitivity_task(kind, names, params, gate, operating, setup, maneuver, n_steps, dt, position, tangents):
    """On a worker: one chunk of a sensitivity, the same jitted call a local run makes for it."""
    from .sensitivities import metric_jvp

    value, derivs = metric_jvp(kind, names, params, gate, operating, setup, maneuver, n_steps, dt, position, tangents)
    return np.asarray(value), np.asarray(derivs)


def sensitivity_on_ray(
    profile, sim, maneuver, n_steps: int, position: bool, address: str, *, names=None, progress=True
):
    """`author.fit.sensitivities.sensitivity` with its parameter chunks as Ray tasks (the same chunks and tangents)."""
    import numpy as np

    from physics.simulate import setup_arrays
    from physics.smooth_metrics import SMOOTH_METRIC_KEYS

    from .progress import progress_bar
    from .sensitivities import Sensitivity, sensitivity_names, tangent_chunks

    names = tuple(names or sensitivity_names(profile))
    n = len(names)
    chunks = tangent_chunks(n)
    host = lambda tree: {k: np.asarray(v) for k, v in tree.items()}  # noqa: E731
    setup = np.asarray(setup_arrays(sim.setup))
    scaled = np.zeros((len(SMOOTH_METRIC_KEYS), n))
    values = None
    with Cluster(address):
        ray = _ray()
        remote = ray.remote(num_cpus=1, max_retries=TASK_RETRIES, retry_exceptions=False)(_sensitivity_task)
        refs = {}
        for idx, tangents in chunks:
            args = (sim.kind, names, host(sim.params), host(sim.gate), host(sim.operating), setup, maneuver)
            refs[remote.remote(*args, n_steps, sim.dt, position, tangents)] = idx
        bar = progress_bar(len(chunks), "sensitivity (ray)", progress)
        try:
            pending = list(refs)
            while pending:
                ready, pending = ray.wait(pending, num_returns=1)
                for ref in ready:
                    idx = refs[ref]
                    value, derivs = ray.get(ref)
                    values = value
                    scaled[:, idx] = derivs[: len(idx)].T
                    bar.update(1)
        except KeyboardInterrupt:
            for ref in pending:
                ray.cancel(ref, force=True)
            raise StudyCancelled(len(chunks) - len(pending), len(chunks), len(pending)) from None
        finally:
            bar.close()
    return Sensitivity(SMOOTH_METRIC_KEYS, list(names), values, scaled)
