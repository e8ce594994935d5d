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
from qgf_core.rollouts.recorder import EpisodeResult, RecordConfig, episode_seed, noise_seed, run_episode


class _FrameBuffer:
    """Stands in for the dataset writer inside a worker process: keeps the episode's frames to send back."""

    def __init__(self):
        self.frames: list[dict] = []

    def add_frame(self, frame: dict) -> None:
        self.frames.append(frame)


_WORKER: dict = {}


def _worker_start(factory) -> None:
    """Worker process start-up: build this process's own simulator and chunk source once."""
    import torch

    torch.set_num_threads(1)  # one core per worker; more threads only fight each other
    embodiment, source = factory()
    _WORKER.update(embodiment=embodiment, source=source)


def _worker_episode(job: tuple[int, int, int, RecordConfig]) -> tuple[int, list[dict], EpisodeResult]:
    index, scene, noise, config = job
    buffer = _FrameBuffer()
    embodiment = _WORKER["embodiment"]
    embodiment.episode_index = index
    result = run_episode(embodiment, _WORKER["source"], buffer, seed=scene, config=config, noise=noise)
    return index, buffer.frames, result


def record_parallel(writer, config: RecordConfig, factory, finished: Callable[[EpisodeResult, int | None], None]) -> None:
    """Episodes in `config.workers` processes (spawned: no inherited rendering context or torch threads),
    each seeded exactly as the serial loop seeds it, and written here strictly in episode order."""
    import multiprocessing as mp

    first = writer.num_episodes
    jobs = [(i, episode_seed(config.seed, i, config.scene_repeats), noise_seed(config.seed, i), config)
            for i in range(first, first + config.episodes)]
    ctx = mp.get_context("spawn")
    workers = min(config.workers, len(jobs))
    pool = ctx.Pool(processes=workers, initializer=_worker_start, initargs=(factory,))
    # At most 2 episodes per worker in flight: writing is serial here, so without a bound the workers run
    # ahead and their finished episodes pile up in this process's memory (measured: +0.3 GB a minute).
    todo, in_flight = iter(jobs), collections.deque()

    def submit() -> None:
        job = next(todo, None)
        if job is not None:
            in_flight.append(pool.apply_async(_worker_episode, (job,)))

    try:
        for _ in range(2 * workers):
            submit()
        while in_flight:
            index, frames, result = in_flight.popleft().get()  # in order, while later ones run
            submit()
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
