"""`qgf record --ray`: whole episodes on Ray actors (one machine or a cluster), written here in order.

Each actor is one process with one CPU that builds its simulator(s) and chunk source once
(`command.SimEpisodeFactory`) and runs units of `batch` consecutive episodes exactly as a `--workers`
process does (`parallel._worker_episodes`: the same scene and noise seeds), returning their frames.
This process, the only writer, writes them to the one LeRobotDataset strictly in episode order, with
at most 2 units per actor submitted and not yet written (as `--workers` bounds its pool).

A killed actor (its process, or its node) loses no finished episode and writes none twice: nothing an
actor holds is written until it returns, Ray restarts the actor (its factory builds again) and re-runs
the units it had not returned, and the seeds make the re-run the same episodes. Ray is optional
(`pip install qgf[ray]`) and imported only here, only when asked for. `qgf probe --ray` runs whole
states through the same `run_on_actors` (qgf_core/probe/probe.py).
"""

from __future__ import annotations

import os
import signal
import threading
from typing import Any, Callable

from qgf_core.errors import QGFError
from qgf_core.rollouts.parallel import _worker_episodes, _worker_start, episode_groups, write_group
from qgf_core.rollouts.recorder import EpisodeResult, RecordConfig

RESTARTS = 4  # times Ray restarts one actor (and retries the units it held) before the run stops
ACTOR_NAME = "qgf-record-"  # `qgf record`'s actors are named qgf-record-<k> in this driver's namespace


def import_ray():
    """The `ray` module, or one sentence saying how to install it."""
    try:
        import ray
    except ImportError:
        raise QGFError("--ray needs Ray, which is not installed: pip install qgf[ray] (or uv sync --extra ray).") from None
    return ray


def connect(address: str | None) -> bool:
    """Connect this process to Ray: the instance already initialised here, else `address` (a cluster:
    auto, HOST:PORT or ray://HOST:PORT), else $RAY_ADDRESS, else a new local instance with this
    machine's CPUs. True when this call started the connection (the caller shuts it down)."""
    ray = import_ray()
    if ray.is_initialized():
        return False
    target = address or os.environ.get("RAY_ADDRESS") or "local"
    main = threading.current_thread() is threading.main_thread()
    sigterm = signal.getsignal(signal.SIGTERM) if main else None
    try:
        # Actors' output stays in Ray's session logs: the progress bar is this process's.
        ray.init(address=target, log_to_driver=False, logging_level="warning",
                 **({"include_dashboard": False} if target == "local" else {}))
    except ConnectionError as exc:
        raise QGFError(f"No Ray cluster at {target!r} ({exc}); start one with `ray start --head`, or leave --ray-address out for a local instance.") from None
    finally:
        if main:  # ray.init makes SIGTERM exit at once; `kill PID` stops a recording like Ctrl-C (recorder.sigterm_as_interrupt)
            signal.signal(signal.SIGTERM, sigterm)
    return True


class EpisodeActor:
    """One Ray actor: a `--workers` process's state (simulators, chunk source), built once."""

    def __init__(self, factory, batch: int):
        _worker_start(factory, batch)

    def run(self, jobs: list[tuple[int, int, int]], config: RecordConfig) -> list[tuple[int, list[dict], EpisodeResult]]:
        return _worker_episodes(jobs, config)

    def pid(self) -> int:  # answered from its own concurrency group, even while `run` is busy
        return os.getpid()


def record_ray(writer, config: RecordConfig, finished: Callable[[EpisodeResult, int | None], None], *, factory,
               address: str | None = None, actors: int | None = None) -> None:
    """Episodes on `actors` Ray actors (default: one per CPU of the cluster), seeded as the serial loop
    seeds them and written here strictly in episode order (a `run_episodes` for `record_session`)."""
    first, jobs, groups = episode_groups(writer, config)
    run_on_actors(EpisodeActor, (factory, config.batch), groups, lambda actor, group: actor.run.remote(group, config),
                  lambda episodes: write_group(writer, episodes, jobs, first, finished),
                  address=address, actors=actors, what=lambda group: f"episodes {group[0][0]}-{group[-1][0]}",
                  again="--resume continues")


def run_on_actors(actor_class, init_args: tuple, units: list, call: Callable[[Any, Any], Any], write: Callable[[Any], None], *,
                  address: str | None, actors: int | None, what: Callable[[Any], str], again: str, name: str = ACTOR_NAME) -> None:
    """Run `call(actor, unit)` for every unit on `actors` Ray actors of `actor_class(*init_args)` (default:
    one per CPU of the cluster, one CPU each, named `name`<k>), and `write(result)` each unit's result
    here in the units' order. An actor that dies is restarted (up to RESTARTS times) and the units it had
    not returned run again; `what(unit)` names a unit, and `again` how to go on, in the sentence when
    that is not enough."""
    ray = import_ray()
    if not units:
        return
    started = connect(address)
    pool: list[Any] = []
    try:
        count = min(actors or max(1, int(ray.cluster_resources().get("CPU", 1))), len(units))
        remote = ray.remote(num_cpus=1, max_restarts=RESTARTS, max_task_retries=RESTARTS,
                            concurrency_groups={"info": 1})(actor_class)
        pool = [remote.options(name=f"{name}{k}").remote(*init_args) for k in range(count)]
        _drive(ray, pool, units, call, write, what, again)
    finally:
        for actor in pool:  # unfinished units are dropped; every written one stays
            ray.kill(actor, no_restart=True)
        if started:
            ray.shutdown()


def _drive(ray, pool: list, units: list, call: Callable[[Any, Any], Any], write: Callable[[Any], None],
           what: Callable[[Any], str], again: str) -> None:
    """Keep every actor busy (2 units queued on each, the next one waiting while it runs the first),
    with at most 2 units per actor between the oldest unwritten one and the newest submitted, and
    write each unit once it and all before it have returned."""
    window = 2 * len(pool)
    load = {k: 0 for k in range(len(pool))}
    pending: dict[Any, tuple[int, int]] = {}  # object ref -> (unit, actor)
    done: dict[int, Any] = {}
    head = submitted = 0
    while head < len(units):
        while submitted < min(head + window, len(units)) and min(load.values()) < 2:
            k = min(load, key=load.get)
            pending[call(pool[k], units[submitted])] = (submitted, k)
            load[k] += 1
            submitted += 1
        if head in done:
            write(done.pop(head))
            head += 1
            continue
        ready, _ = ray.wait(list(pending), num_returns=1)
        for ref in ready:
            unit, k = pending.pop(ref)
            load[k] -= 1
            try:
                done[unit] = ray.get(ref)
            except ray.exceptions.RayActorError as exc:
                text = str(exc)
                if "creation task" in text:  # its constructor raised: no restart helps
                    cause = [line.strip() for line in text.splitlines() if line.strip()][-1]
                    raise QGFError(f"Ray actor {k} could not build its simulator and policy ({cause}); every node needs qgf "
                                   "installed and the --policy / --critic paths this machine has.") from None
                raise QGFError(
                    f"Ray actor {k} died running {what(units[unit])} and could not be restarted "
                    f"({RESTARTS} restarts; {text.splitlines()[0]}); everything before it is saved: {again}."
                ) from None
