"""`qgf record` end to end: resolve what was asked (policy or server, critic, robot or simulator), open
the dataset and the session (checked against the stored one with --resume), and run the episode loop
of `recorder.py` (or its worker pool, `parallel.py`) behind a progress bar.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Callable

from qgf_core.errors import QGFError
from qgf_core.rollouts.dataset import FPS
from qgf_core.rollouts.parallel import record_parallel
from qgf_core.rollouts.recorder import RecordConfig, SessionProgress, SimEmbodiment, episode_seed, record_batched, record_session
from qgf_core.rollouts.session import EpisodeRecord, Session, write_session
from qgf_core.sim.configuration_sim import ACTION_NAMES as SIM_ACTION_NAMES  # one spelling, in the sim layer
from qgf_core.sim.configuration_sim import CAMERAS as SIM_CAMERAS
from qgf_core.sim.configuration_sim import STATE_NAMES as SIM_STATE_NAMES


# Fields of a session that must agree when --resume appends to it (field, how to name it to the user).
_RESUME_FIELDS = (
    ("condition", "--condition"), ("beta", "--beta"), ("replan_every", "--replan-every"),
    ("timeout_s", "--timeout-s"), ("source", "--robot-config"), ("distractor", "--distractor"), ("fps", "fps"),
    ("frames", "--frames"),
)


def _fingerprint(identity: dict | None) -> str | None:
    return (identity or {}).get("fingerprint")


def resume_session(root: Path, wanted: Session, seed: int | None) -> Session:
    """The stored session of `root`, checked against this run's settings; episodes the dataset holds but
    the session missed (a kill between the two writes) get a record rebuilt from the dataset and labels."""
    from qgf_core.rollouts.dataset import episode_lengths
    from qgf_core.rollouts.labels import read_labels
    from qgf_core.rollouts.session import read_session

    stored = read_session(root)
    if _fingerprint(stored.policy) != _fingerprint(wanted.policy):
        raise QGFError(
            f"{root} was recorded with policy {stored.policy.get('name')!r} (fingerprint {_fingerprint(stored.policy)}), "
            f"not {wanted.policy.get('name')!r}; pass the same --policy or record into a new --name."
        )
    if _fingerprint(stored.critic) != _fingerprint(wanted.critic):
        raise QGFError(
            f"{root} was recorded with critic {(stored.critic or {}).get('name')!r}, not {(wanted.critic or {}).get('name')!r}; "
            "pass the same --critic or record into a new --name."
        )
    for name, option in _RESUME_FIELDS:
        if getattr(stored, name) != getattr(wanted, name):
            raise QGFError(
                f"{root} was recorded with {option} {getattr(stored, name)!r}, this run has {getattr(wanted, name)!r}; "
                "use the same settings to --resume or record into a new --name."
            )
    for key, option, default in (("scene_repeats", "--scene-repeats", 1), ("noise_scale", "--noise-scale", 1.0)):
        if stored.extra.get(key, default) != wanted.extra.get(key, default):
            raise QGFError(
                f"{root} was recorded with {option} {stored.extra.get(key, default)!r}, this run has {wanted.extra.get(key, default)!r}; "
                "use the same settings to --resume or record into a new --name."
            )
    if seed is not None and seed != stored.seed:
        raise QGFError(f"{root} was recorded with --seed {stored.seed}; leave --seed out (or pass {stored.seed}) to --resume.")
    known = {e.episode_index for e in stored.episodes}
    labels = read_labels(root)
    for index, length in enumerate(episode_lengths(root)):
        if index not in known:
            label = labels.get(index)
            stored.episodes.append(EpisodeRecord(
                episode_index=index,
                seed=episode_seed(stored.seed, index, stored.extra.get("scene_repeats", 1)) if stored.source == "sim" else None,
                sim_outcome=label.outcome if label is not None and label.source != "operator" else None,
                # Decision frames only: the control steps are not known here, so the stored frames stand in.
                duration_s=round(length / stored.fps, 4), steps=length, frames=None if stored.frames == "all" else length,
            ))
    stored.episodes.sort(key=lambda e: e.episode_index)
    write_session(root, stored)
    return stored





@dataclass
class RecordRequest:
    """Everything `qgf record` was asked for (the CLI fills it; tests may too)."""

    root: Path  # dataset directory (data/raw/<name>)
    episodes: int = 10  # episodes to record in this run
    policy: str | None = None  # checkpoint dir or hub id; None: the shipped simulator policy
    critic_dir: Path | None = None  # critic directory; None records the frozen baseline
    guidance: "GuidanceConfig | None" = None  # how the critic steers (beta, clip, ensemble, gate, best-of-N); None: the paper's defaults
    condition: str | None = None  # free-text tag stored in the session (None: baseline, or GuidanceConfig.condition_tag())
    distractor: bool = False  # simulator tape-measure distractor
    seed: int | None = None  # session seed (None: 0, or the stored one with resume)
    timeout_s: float = 180.0  # the paper's clock
    replan_every: int = 50  # actions executed per chunk
    image_size: int = 64  # simulator camera size
    resume: bool = False  # append to an existing dataset
    device: str = "auto"  # torch device of the policy and critic
    robot_config: Path | None = None  # lerobot RobotConfig file: record on that robot
    server: str | None = None  # HOST:PORT of `qgf serve`: chunks come from there
    video: bool | None = None  # cameras as videos (None: images in sim, videos on a robot)
    workers: int = 1  # simulator: parallel episode processes (episodes still seeded and written in order)
    scene_repeats: int = 1  # simulator: K consecutive episodes share a scene (each its own sampler noise)
    noise_scale: float = 1.0  # multiply the sampler's initial noise (exploration for critic data; 1: stock)
    frames: str = "all"  # "all": store every frame; "decisions": only the frames where a chunk was produced
    batch: int = 1  # simulator: episodes in flight per process, their decisions in one batched policy call
    remote_source: Any = None  # with `server`: the connected qgf_core.serve.client.RemoteChunkSource
    outcome_from: list[str] | None = None  # robot: scripted operator answers (tests, unattended runs)
    prompt: Callable[[str], str] | None = None  # robot: how the operator is asked (default: the terminal)
    operator_stop: Callable[[int, float], bool] | None = None  # robot: scripted "end this episode now" (episode, s since first motion)


def _scripted_prompt(answers: list[str]) -> Callable[[str], str]:
    pending = list(answers)

    def prompt(question: str) -> str:
        if "outcome" not in question:
            return ""  # "press Enter to start"
        if not pending:
            raise QGFError("--outcome-from ran out of answers; give one outcome per episode.")
        return pending.pop(0)

    return prompt


def _terminal_prompt(question: str) -> str:
    from rich.prompt import Prompt

    return Prompt.ask(question, default="" if "Enter" in question else None) or ""


def _chunk_source(request: RecordRequest, seed: int):
    """(source, policy identity, critic identity, guidance dict, policy camera keys or None)."""
    from qgf_core.device import resolve_device

    if request.server is not None:
        # Built by the caller (qgf_cli imports qgf_core.serve.client): rollouts stays below serve.
        if request.remote_source is None:
            raise QGFError("--server needs a remote chunk source; record through `qgf record --server` (or pass RecordRequest.remote_source).")
        source = request.remote_source
        # What the server runs (policy, critic, guidance) is what this session records.
        return source, source.policy_identity, source.critic_identity, source.guidance, list(source.camera_keys) or None

    from qgf_core.policy.loading import load_policy

    device = resolve_device(request.device)
    policy = load_policy(request.policy, device=device)
    critic, guidance, critic_id = _load_critic(request, policy, device)
    from qgf_core.rollouts.sources import LocalPolicySource

    source = LocalPolicySource(policy, critic=critic, guidance=guidance, seed=seed, noise_scale=request.noise_scale)
    return source, policy.identity, critic_id, (guidance.to_dict() if guidance else None), list(policy.camera_keys)


def _load_critic(request: RecordRequest, policy, device: str):
    """(critic or None, GuidanceConfig or None, critic identity or None) for an in-process source."""
    if request.critic_dir is None:
        return None, None, None
    from qgf_core.critic.artifact import critic_identity, load_critic
    from qgf_core.guidance.configuration_guidance import GuidanceConfig

    critic = load_critic(request.critic_dir, policy=policy.identity, token_form=policy.token_form, device=device)
    return critic, request.guidance or GuidanceConfig(), critic_identity(request.critic_dir)


@dataclass
class SimEpisodeFactory:
    """Builds (simulator embodiment, in-process chunk source) in a worker process: picklable settings only."""

    policy: str | None
    critic_dir: Path | None
    guidance: dict | None
    device: str
    seed: int
    noise_scale: float
    image_size: int
    distractor: bool
    timeout_s: float

    def __call__(self):
        from qgf_core.device import resolve_device
        from qgf_core.guidance.configuration_guidance import GuidanceConfig
        from qgf_core.policy.loading import load_policy
        from qgf_core.rollouts.sources import LocalPolicySource

        device = resolve_device(self.device)
        policy = load_policy(self.policy, device=device)
        request = RecordRequest(root=Path("."), critic_dir=self.critic_dir,
                                guidance=GuidanceConfig.from_dict(self.guidance) if self.guidance else None)
        critic, guidance, _ = _load_critic(request, policy, device)
        source = LocalPolicySource(policy, critic=critic, guidance=guidance, seed=self.seed, noise_scale=self.noise_scale)
        return self.embodiment(), source

    def embodiment(self) -> SimEmbodiment:
        """One more simulator (episodes in flight with --batch share the worker's policy)."""
        from qgf_core.sim.configuration_sim import SimConfig
        from qgf_core.sim.env import BottleToBoxEnv

        return SimEmbodiment(BottleToBoxEnv(SimConfig(image_size=self.image_size, distractor=self.distractor, timeout_s=self.timeout_s)))


def _embodiment(request: RecordRequest, use_videos: bool | None):
    """(embodiment, features, robot_type)."""
    from qgf_core.rollouts.dataset import rollout_features

    decisions = request.frames == "decisions"
    if request.robot_config is not None:
        from qgf_core.rollouts.robot import RobotEmbodiment, load_robot_config, make_robot, robot_features

        robot = make_robot(load_robot_config(request.robot_config))
        videos = True if use_videos is None else use_videos
        hw, cameras, state_names, action_names = robot_features(robot, videos)
        features = rollout_features(cameras, state_names, action_names, use_videos=videos, decision_frames=decisions)
        for key in (k for k in hw if k.startswith("observation.images.")):
            features[key] = hw[key]  # keep lerobot-record's exact camera spec (depth flag)
        prompt = request.prompt or (_scripted_prompt(request.outcome_from) if request.outcome_from else _terminal_prompt)
        robot.connect()
        embodiment = RobotEmbodiment(robot, state_names, action_names, list(cameras), fps=FPS, prompt=prompt,
                                     keyboard=request.outcome_from is None and request.prompt is None,
                                     stop=request.operator_stop)
        return embodiment, features, robot.name

    from qgf_core.sim.configuration_sim import SimConfig

    from qgf_core.sim.env import BottleToBoxEnv

    env = BottleToBoxEnv(SimConfig(image_size=request.image_size, distractor=request.distractor, timeout_s=request.timeout_s))
    size = (request.image_size, request.image_size)
    features = rollout_features({cam: size for cam in SIM_CAMERAS}, list(SIM_STATE_NAMES), list(SIM_ACTION_NAMES),
                                use_videos=bool(use_videos), decision_frames=decisions)
    return SimEmbodiment(env), features, "qgf_sim"


def _default_condition(critic_id, guidance: dict | None, beta: float | None) -> str:
    """baseline without a critic; else the guidance's own tag (a served critic's guidance included)."""
    if critic_id is None:
        return "baseline"
    if guidance:
        from qgf_core.guidance.configuration_guidance import GuidanceConfig

        known = {f.name for f in fields(GuidanceConfig)}  # a server of another version may send more
        try:
            return GuidanceConfig.from_dict({k: v for k, v in guidance.items() if k in known}).condition_tag()
        except (QGFError, TypeError, ValueError):
            pass
    return f"qgf-beta{beta:g}"

def record(request: RecordRequest, console=None) -> SessionProgress:
    """`qgf record`: set up source, embodiment, dataset and session; record with a progress bar."""
    from qgf_core import __version__
    from qgf_core.progress import progress
    from qgf_core.rollouts.dataset import RolloutWriter
    from qgf_core.rollouts.recovery import open_recording
    from qgf_core.rollouts.session import read_session

    request.resume = open_recording(request.root, resume=request.resume, episodes=request.episodes, console=console)  # torn episode rolled back
    seed = request.seed
    if request.resume and seed is None:
        seed = read_session(request.root).seed
    seed = 0 if seed is None else int(seed)
    parallel = request.workers > 1 and request.robot_config is None and request.server is None
    if request.batch > 1 and (request.robot_config is not None or request.server is not None):
        raise QGFError("--batch runs several simulator episodes against the in-process policy; leave it out with --robot-config or --server.")
    config = RecordConfig(episodes=request.episodes, seed=seed, replan_every=request.replan_every, timeout_s=request.timeout_s,
                          scene_repeats=request.scene_repeats, workers=request.workers if parallel else 1, frames=request.frames,
                          batch=request.batch)
    if request.noise_scale != 1.0 and request.server is not None:
        raise QGFError("--noise-scale applies to the in-process sampler; leave it out with --server.")
    if not (request.noise_scale > 0) or request.noise_scale == float("inf"):
        raise QGFError(f"--noise-scale must be a positive number (got {request.noise_scale}).")
    source, policy_id, critic_id, guidance, policy_cameras = _chunk_source(request, seed)
    embodiment, features, robot_type = _embodiment(request, request.video)
    run_episodes = None  # the serial loop of recorder.record_session, or the worker pool of parallel.py
    if parallel:
        factory = SimEpisodeFactory(policy=request.policy, critic_dir=request.critic_dir, guidance=guidance, device=request.device,
                                    seed=seed, noise_scale=request.noise_scale, image_size=request.image_size,
                                    distractor=request.distractor, timeout_s=request.timeout_s)
        run_episodes = functools.partial(record_parallel, factory=factory)
    elif config.batch > 1:
        run_episodes = functools.partial(record_batched, embodiment=embodiment, source=source,
                                         embodiment_factory=lambda: _embodiment(request, request.video)[0])
    beta = (guidance or {}).get("beta")
    beta = None if critic_id is None or beta is None else (float(beta) if beta != "inf" else float("inf"))
    condition = request.condition or _default_condition(critic_id, guidance, beta)
    try:
        recorded = [k.removeprefix("observation.images.") for k in features if k.startswith("observation.images.")]
        if policy_cameras is not None:
            missing = [k for k in policy_cameras if k.removeprefix("observation.images.") not in recorded]
            if missing:
                raise QGFError(f"The policy needs cameras {missing} but the {embodiment.source} gives {recorded}; name the robot's cameras like the policy's.")
        session = Session(
            condition=condition, policy=policy_id, critic=critic_id, beta=beta, guidance=guidance, seed=seed,
            replan_every=request.replan_every, timeout_s=request.timeout_s, fps=FPS, source=embodiment.source,
            distractor=request.distractor if embodiment.source == "sim" else False, frames=request.frames,
            extra={k: v for k, v in {"server": request.server, "robot_type": robot_type,
                                     "robot_config": str(request.robot_config) if request.robot_config else None,
                                     "scene_repeats": request.scene_repeats if request.scene_repeats != 1 else None,
                                     "noise_scale": request.noise_scale if request.noise_scale != 1.0 else None}.items() if v},
            qgf_version=__version__,
        )
        if request.resume:  # settings first: a mismatch is named by its option before the dataset is opened
            session = resume_session(request.root, session, request.seed)
        writer = RolloutWriter(request.root, features, fps=FPS, robot_type=robot_type, resume=request.resume)
        if not request.resume:
            write_session(request.root, session)  # a session file from the start, so --resume works after a kill
        with progress(console) as bar:
            task = bar.add_task(f"record {request.root.name}", total=config.episodes, info="0 successes")

            def on_episode(figures: SessionProgress) -> None:
                bar.update(task, completed=figures.done,
                           info=f"{figures.successes} successes, {figures.steps_per_s:.0f} steps/s")

            def on_frame(figures: SessionProgress, frames: int, wall_s: float) -> None:
                rate = (figures.steps + frames) / max(figures.wall_s + wall_s, 1e-9)
                bar.update(task, info=f"{figures.successes} successes, {rate:.0f} steps/s (episode frame {frames})")

            return record_session(embodiment, source, writer, session, config, on_episode=on_episode,
                                  on_frame=None if run_episodes is not None else on_frame, run_episodes=run_episodes)
    finally:
        for part in (embodiment, source):
            close = getattr(part, "close", None)
            if close is not None:
                close()
