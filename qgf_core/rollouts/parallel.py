"""`qgf record --workers N` on the simulator: episodes in N spawned processes, written here in order.

Each worker builds its own simulator and chunk source once (`command.SimEpisodeFactory`, picklable settings
only), runs whole episodes exactly as the serial loop of `recorder.py` would (same scene and noise
seeds) into a frame buffer, and sends the frames back; this process writes them to the one
LeRobotDataset strictly in episode order, so the dataset does not depend on the worker count.
"""

from __future__ import annotations

import collections
from typing import Callable

from qgf_core.errors import QGFError
from qgf_core.rollouts.recorder import (EpisodeResult, FrameBuffer, RecordConfig, episode_seed, noise_seed, run_episode,
                                        run_episodes_batched)


_WORKER: dict = {}


def _worker_start(factory, batch: int = 1) -> None:
    """Worker process start-up: build this process's own simulator(s) and chunk source once."""
    import torch

    torch.set_num_threads(1)  # one core per worker; more threads only fight each other
    embodiment, source = factory()
    extra = [factory.embodiment() for _ in range(batch - 1)] if batch > 1 else []  # more simulators, one policy
    _WORKER.update(embodiment=embodiment, source=source, embodiments=[embodiment, *extra])


def _worker_episodes(jobs: list[tuple[int, int, int]], config: RecordConfig) -> list[tuple[int, list[dict], EpisodeResult]]:
    """Run a group of consecutive episodes: one by one, or all in flight with batched decisions (--batch)."""
    out: list[tuple[int, list[dict], EpisodeResult]] = []
    if config.batch > 1 and len(jobs) > 1:
        embodiments = _WORKER["embodiments"][: len(jobs)]
        run_episodes_batched(embodiments, _WORKER["source"], jobs, config,
                             lambda index, buffer, result: out.append((index, buffer.frames, result)))
        return out
    for index, scene, noise in jobs:
        buffer = FrameBuffer()
        embodiment = _WORKER["embodiment"]
        embodiment.episode_index = index
        result = run_episode(embodiment, _WORKER["source"], buffer, seed=scene, config=config, noise=noise)
        out.append((index, buffer.frames, result))
    return out


def record_parallel(writer, config: RecordConfig, factory, finished: Callable[[EpisodeResult, int | None], None]) -> None:
    """Episodes in `config.workers` processes (spawned: no inherited rendering context or torch threads),
    each seeded exactly as the serial loop seeds it, and written here strictly in episode order."""
    import multiprocessing as mp

    first = writer.num_episodes
    jobs = [(i, episode_seed(config.seed, i, config.scene_repeats), noise_seed(config.seed, i))
            for i in range(first, first + config.episodes)]
    # A worker's unit of work: `batch` consecutive episodes (run in lockstep there with --batch), else one.
    groups = [jobs[g : g + config.batch] for g in range(0, len(jobs), config.batch)]
    ctx = mp.get_context("spawn")
    workers = min(config.workers, len(groups))
    pool = ctx.Pool(processes=workers, initializer=_worker_start, initargs=(factory, config.batch))
    # At most 2 groups per worker in flight: writing is serial here, so without a bound the workers run
    # ahead and their finished episodes pile up in this process's memory (measured: +0.3 GB a minute).
    todo, in_flight = iter(groups), collections.deque()

    def submit() -> None:
        group = next(todo, None)
        if group is not None:
            in_flight.append(pool.apply_async(_worker_episodes, (group, config)))

    try:
        for _ in range(2 * workers):
            submit()
        while in_flight:
            episodes = in_flight.popleft().get()  # in order, while later ones run
            submit()
            for index, frames, result in episodes:
                if index != writer.num_episodes:
                    raise QGFError(f"Episode {index} came back out of order (the dataset holds {writer.num_episodes}); nothing after it was written.")
                try:
                    for frame in frames:
                        writer.add_frame(frame)
                except BaseException:
                    writer.discard_episode()
                    raise
                finished(result, jobs[index - first][1])
        pool.close()
    except BaseException:
        pool.terminate()  # unfinished episodes are dropped; every written one stays
        raise
    finally:
        pool.join()
