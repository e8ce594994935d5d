"""`qgf probe`: ground truth from the simulator for a critic's ranking of sampled chunks.

    from qgf_core.probe.configuration_probe import ProbeConfig
    from qgf_core.probe.probe import run_probe
    payload = run_probe(ProbeConfig(states=10, chunks=8, rollouts=4, seed=300000), out="probe.json")
    payload["summary"]   # mean_p, oracle, oracle_heldout, headroom, (spearman, regret, critic_p)

`configuration_probe` is cheap to import; `probe` imports numpy only at module level (torch,
mujoco and the policy load inside the functions that use them).
"""
