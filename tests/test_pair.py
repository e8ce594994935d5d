"""`qgf pair`: which paired seeds to picture (the frozen session failed, the guided one succeeded)."""

from __future__ import annotations

import pytest


def _session(root, outcomes: dict[int, str], critic=None):
    from qgf_core.rollouts.labels import set_label
    from qgf_core.rollouts.session import EpisodeRecord, Session, write_session

    root.mkdir(parents=True)
    episodes = [EpisodeRecord(episode_index=i, seed=seed, sim_outcome=o, steps=10) for i, (seed, o) in enumerate(outcomes.items())]
    write_session(root, Session(condition="x", policy={}, critic=critic, episodes=episodes))
    for i, outcome in enumerate(outcomes.values()):
        set_label(root, i, outcome, "simulator")
    return root


def test_pairs_are_the_seeds_guidance_turned_around(tmp_path):
    from qgf_core.report.pair import find_pairs

    frozen = _session(tmp_path / "frozen", {7: "failure", 8: "success", 9: "timeout", 10: "failure", 11: "failure"})
    guided = _session(tmp_path / "guided", {7: "success", 8: "failure", 9: "success", 10: "failure"})
    assert find_pairs(frozen, guided) == [7, 9]  # 11 has no guided episode; 8 went the other way


def test_replay_needs_a_guided_session(tmp_path):
    from qgf_core.errors import QGFError
    from qgf_core.report.pair import replay_pair

    frozen = _session(tmp_path / "frozen", {7: "failure"})
    other = _session(tmp_path / "other", {7: "success"})
    with pytest.raises(QGFError, match="not recorded with a critic"):
        replay_pair(frozen, other, 7, tmp_path / "pairs")
