"""What trains: the paper's algorithms and one run of them (arXiv 2412.20537, sec. 3 and 4).

The agents' contracts (``contracts``), the H-step estimators (``estimators``: ``eq:n_step_q``,
``eq:n_step_retrace``), networks, the replay, the models an expansion rolls out (``models``: the
oracle; ``ensemble``: the learned MBPO-style ensemble), the agents (``continuous``: SAC and DDPG
with critic expansion, actor expansion and Retrace; ``dqn``), one compiled training program per
config (``train``, made from ``factories``), the measurements a run makes at its checkpoints
(``target_analysis``: Q3; ``probes``: Q4 and Q5), a run's checkpoint and its record.

This floor imports only the floor below it (``dimreturn.config``, ``dimreturn.envs``,
``dimreturn.files``, ``dimreturn.compile_cache``); nothing here plans, stores or aggregates
many runs (:mod:`dimreturn.campaign`, :mod:`dimreturn.analysis`).
"""
