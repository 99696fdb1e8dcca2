"""Where the edge's work runs: in this process (the default, nothing to install) or as Ray
tasks on a local runtime or a cluster (`pip install fedrc-edge[ray]`).

Both run the same functions on the same inputs: a vehicle's local update is
`run_vehicle_job` (its seed, its frames, torch's thread count all travel with the job), and
results are consumed in a fixed order (the vehicles', the files'), so the aggregate does not
depend on which task finishes first and Ray's results are bit-identical to in-process ones.
"""

from __future__ import annotations

import functools
import os
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, Protocol, TypeVar

from ..errors import FedrcError, UsageError
from ..runtime.work import Mapper

if TYPE_CHECKING:
    import torch

    from ..strategies import ClientContext
    from .frames import VehicleFrames
    from .training import TrainConfig, TrainResult

T = TypeVar("T")
R = TypeVar("R")


@dataclass
class VehicleJob:
    """Everything one vehicle's local update needs, and nothing shared."""

    vehicle_id: str
    model: tuple[str, int]  # name, classes
    start: dict[str, torch.Tensor]  # the full model state it starts from
    ctx: ClientContext
    strategy: dict[str, Any]  # as checkpoint headers record it
    train: TrainConfig
    frames: VehicleFrames
    seed: int
    device: str
    threads: int  # torch's intra-op threads, as in the process that made the job
    measure_start: bool = False  # the first edge round of a weighting on start losses


def run_vehicle_job(job: VehicleJob, model: torch.nn.Module | None = None,
                    on_step: Callable[[], None] | None = None) -> TrainResult:
    """A vehicle's local update from its job (``model``: a built model to reuse)."""
    import torch

    from ..strategies import strategy_from_json
    from .training import train_vehicle

    if torch.get_num_threads() != job.threads:
        torch.set_num_threads(job.threads)
    net = model if model is not None else _worker_model(job.model)
    net.load_state_dict(job.start)
    strategy = strategy_from_json(job.strategy)
    return train_vehicle(net, job.frames, job.train, strategy.client(job.ctx), job.seed,
                         torch.device(job.device), on_step,
                         measure_start=job.measure_start)


_BUILT: dict[tuple[str, int], torch.nn.Module] = {}


def _worker_model(spec: tuple[str, int]) -> torch.nn.Module:
    """A model built once per worker process (every job loads its full state into it)."""
    from ..models import build_model

    if spec not in _BUILT:
        _BUILT[spec] = build_model(*spec)
    return _BUILT[spec]


class Executor(Mapper, Protocol):
    """Runs vehicles' local updates and per-item functions (``work.Mapper``), results in
    input order."""

    name: str

    def train(self, jobs: Sequence[VehicleJob], model: torch.nn.Module,
              on_step: Callable[[str], None] | None = None) -> Iterator[TrainResult]:
        """Each job's result, in the jobs' order; ``on_step(vehicle_id)`` once per
        optimizer step (as it happens, or when the vehicle's task returns)."""
        ...

    def map(self, fn: Callable[[T], R], items: Sequence[T]) -> Iterator[R]:
        """``fn`` over the items (a module-level function, for Ray), results in order."""
        ...

    def close(self) -> None:
        """Release what the executor started."""
        ...


class LocalExecutor:
    """In this process, one vehicle after another, reusing one model."""

    name = "local"

    def train(self, jobs: Sequence[VehicleJob], model: torch.nn.Module,
              on_step: Callable[[str], None] | None = None) -> Iterator[TrainResult]:
        """One vehicle after another on ``model``."""
        for job in jobs:
            step: Callable[[], None] | None = None
            if on_step is not None:
                step = functools.partial(on_step, job.vehicle_id)
            yield run_vehicle_job(job, model, step)

    def map(self, fn: Callable[[T], R], items: Sequence[T]) -> Iterator[R]:
        """``fn`` over the items, here, in order."""
        return map(fn, items)

    def close(self) -> None:
        """Nothing to release."""


def _env_options() -> dict[str, Any]:
    """Ray options that hand a task or actor what it needs of this process's environment:
    the storage options of `fedrc --storage-option` (credentials otherwise come from each
    node's own standard places). Given per task, they reach a cluster's workers too."""
    from ..files.backends import OPTIONS_ENV

    value = os.environ.get(OPTIONS_ENV)
    return {"runtime_env": {"env_vars": {OPTIONS_ENV: value}}} if value else {}


def _tensor_out(t: torch.Tensor) -> tuple[str, tuple[int, ...], Any]:
    """A tensor as its dtype, shape and raw bytes in a numpy array, which Ray moves without
    a copy; pickling a tensor goes through torch.save, which cost about 70 ms a vehicle for
    a 4 MB model, each way."""
    import torch

    flat = t.detach().cpu().contiguous().reshape(-1)
    return str(flat.dtype).removeprefix("torch."), tuple(t.shape), flat.view(torch.uint8).numpy()


def _tensor_in(packed: tuple[str, tuple[int, ...], Any]) -> torch.Tensor:
    """The tensor back, bit for bit, in memory of its own (Ray's arrays are read-only)."""
    import numpy as np
    import torch

    dtype, shape, raw = packed
    return torch.from_numpy(np.array(raw)).view(getattr(torch, dtype)).reshape(shape)


def _register_tensor_transport(ray: Any) -> None:
    """Ray serializes tensors with :func:`_tensor_out` in this process (each process that
    sends or receives them registers it)."""
    import torch

    ray.util.register_serializer(torch.Tensor, serializer=_tensor_out,
                                 deserializer=_tensor_in)


class _Trainer:
    """A Ray actor that trains vehicles one after another, keeping its process (torch, the
    built model, oneDNN's warm kernels) between them: Ray replaces idle task workers
    freely, and a fresh worker paid torch's import and first steps for every ingest."""

    def __init__(self, task: Callable[[VehicleJob], TrainResult]) -> None:
        import ray

        _register_tensor_transport(ray)
        self._task = task

    def run(self, job: VehicleJob) -> TrainResult:
        return self._task(job)


class RayExecutor:
    """Ray tasks: a fresh local runtime of its own (``address`` None: never a cluster that
    ``RAY_ADDRESS`` or Ray's recorded-cluster file names, which may be long dead) or an
    existing cluster (``"auto"`` or ``"HOST:PORT"``, as `ray.init` takes them). Ray starts
    at the first piece of work, so a command checks its inputs and outputs before it pays
    for Ray. Vehicles train on a pool of trainer actors: one per GPU where the cluster has
    GPUs, else as many per node as it has cores for the torch threads a vehicle runs with
    (the submitting process's: CPU results depend on the thread count). An actor whose
    process dies (killed, out of memory) is restarted and its vehicle retried ``retries``
    times, then the whole call fails naming the vehicle. Per-item work (log statistics)
    runs as plain 1-CPU tasks."""

    name = "ray"

    def __init__(self, address: str | None = None, num_cpus: int | None = None,
                 retries: int = 1, task: Callable[[VehicleJob], TrainResult] = run_vehicle_job
                 ) -> None:
        try:
            import ray
        except ImportError as exc:
            raise UsageError("--executor ray needs Ray: pip install 'fedrc-edge[ray]'") from exc
        self._ray = ray
        self._address = address
        self._num_cpus = num_cpus
        self._connected = False
        self._started = False
        self._gpus = 0
        self._retries = retries
        self._task = task
        self._trainer_cls: Any = None
        self._trainers: list[Any] = []
        self._trainer_threads = 0  # the thread count the actors were made for

    def _connect(self) -> Any:
        """Ray, started (or joined) on first use."""
        ray = self._ray
        if self._connected:
            return ray
        if not ray.is_initialized():
            os.environ.setdefault("RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO", "0")
            # Ray runs workers at nice 15 by default; here they are the work itself, and
            # beside any other busy process they would crawl (we measured 50x)
            os.environ.setdefault("RAY_worker_niceness", "0")
            local = self._address is None
            try:
                ray.init(address="local" if local else self._address,
                         num_cpus=self._num_cpus if local else None,
                         include_dashboard=False, log_to_driver=False,
                         configure_logging=False)
            except (ConnectionError, ValueError, RuntimeError) as exc:
                raise FedrcError(f"cannot start or join Ray at "
                                 f"{self._address or 'a local runtime'}: {exc}") from exc
            self._started = True
        _register_tensor_transport(ray)
        self._gpus = int(ray.cluster_resources().get("GPU", 0))
        self._trainer_cls = ray.remote(max_restarts=self._retries,
                                       max_task_retries=self._retries)(_Trainer)
        self._connected = True
        return ray

    def _pool(self, wanted: int, threads: int) -> list[Any]:
        """The trainer actors, made on first use: as many as can train side by side without
        sharing a core (or a GPU), at most ``wanted``. They reserve no Ray resources, so
        that statistics tasks may use every core between trainings; placing them one slot
        per node's cores is what bounds the load."""
        if self._trainers and self._trainer_threads == threads:
            return self._trainers[:wanted]
        self._kill_trainers()
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        options: list[dict[str, Any]] = []
        if self._gpus:
            options = [{"num_cpus": 0, "num_gpus": 1}] * self._gpus
        else:
            for node in self._ray.nodes():
                if not node.get("Alive"):
                    continue
                cores = int(node["Resources"].get("CPU", 0))
                slots = max(1, cores // max(1, threads)) if cores else 0
                options += [{"num_cpus": 0, "scheduling_strategy":
                             NodeAffinitySchedulingStrategy(node["NodeID"], soft=False)}] * slots
        self._trainers = [self._trainer_cls.options(**o, **_env_options()).remote(self._task)
                          for o in options[: max(1, wanted)]]
        self._trainer_threads = threads
        return self._trainers

    def train(self, jobs: Sequence[VehicleJob], model: torch.nn.Module,
              on_step: Callable[[str], None] | None = None) -> Iterator[TrainResult]:
        """Every vehicle on the trainer actors, each actor one vehicle at a time; results
        taken as they finish, handed on in the vehicles' order."""
        if not jobs:
            return
        ray = self._connect()
        shipped = [replace(job, frames=job.frames.portable(),
                           device="cuda" if self._gpus and job.device != "cpu" else "cpu")
                   for job in jobs]
        pool = self._pool(len(jobs), jobs[0].threads)
        queue = deque(range(len(jobs)))
        running: dict[Any, tuple[int, Any]] = {}

        def start(actor: Any) -> None:
            if queue:
                i = queue.popleft()
                running[actor.run.remote(shipped[i])] = (i, actor)

        for actor in pool:
            start(actor)
        done: dict[int, TrainResult] = {}
        nxt = 0
        while nxt < len(jobs):
            ready, _ = ray.wait(list(running), num_returns=1)
            i, actor = running.pop(ready[0])
            try:
                done[i] = self._get(ready[0], f"vehicle {jobs[i].vehicle_id!r}")
            except BaseException:
                self._kill_trainers()  # a dead actor stays dead; the next call makes new ones
                raise
            start(actor)
            for _ in range(done[i].steps if on_step is not None else 0):
                on_step(jobs[i].vehicle_id)  # type: ignore[misc]
            while nxt in done:  # in the vehicles' order, whatever finished first
                yield done.pop(nxt)
                nxt += 1

    def _kill_trainers(self) -> None:
        for actor in self._trainers:
            self._ray.kill(actor)
        self._trainers = []

    def _get(self, ref: Any, what: str) -> Any:
        """A task's result; our own errors come back as they were raised, a worker that
        died on every try as one error naming ``what``."""
        ray = self._ray
        try:
            return ray.get(ref)
        except ray.exceptions.RayTaskError as exc:  # our own error inside the task
            cause = exc.cause if isinstance(exc.cause, BaseException) else None
            if isinstance(cause, FedrcError):
                raise cause from None
            raise
        except ray.exceptions.RayError as exc:  # the worker died, twice
            raise FedrcError(f"{what}: its Ray task failed and its retry failed too "
                             f"({type(exc).__name__}); nothing was written") from exc

    def map(self, fn: Callable[[T], R], items: Sequence[T]) -> Iterator[R]:
        """One task per item, all submitted at once; results in the items' order."""
        remote = self._connect().remote(fn).options(max_retries=1, num_cpus=1,
                                                    **_env_options())
        refs = [remote.remote(item) for item in items]
        for i, ref in enumerate(refs):  # later tasks keep running meanwhile
            yield self._get(ref, f"task {i + 1} of {len(refs)} ({fn.__name__})")

    def close(self) -> None:
        """Release the trainer actors; shut the runtime down if this executor started it."""
        self._kill_trainers()
        if self._started:
            self._ray.shutdown()
            self._started = False
        self._connected = False


def make_executor(name: str, address: str | None = None) -> Executor:
    """``local`` or ``ray`` (with ``address``: join that cluster)."""
    if name == "local":
        if address is not None:
            raise UsageError("--ray-address needs --executor ray")
        return LocalExecutor()
    if name == "ray":
        return RayExecutor(address)
    raise UsageError(f"unknown executor {name!r}; choose local or ray")
