"""Names for readers: the paper's spelling of envs and methods, shared by figures, tables and the
verdicts' prose (so that code deciding a verdict needs no plotting library)."""

from __future__ import annotations

from dimreturn.config import ENV_LABELS, parse_method

#: The envs in the paper's order.
ENV_ORDER = tuple(ENV_LABELS)
_EXPANSION = {"critic": "CE", "actor": "AE", "retrace": "Retrace"}
_MODEL = {"oracle": "oracle", "ensemble": "NN"}


def env_label(env: str) -> str:
    """'inverted_pendulum' -> 'InvertedPendulum' (the paper's spelling)."""
    return ENV_LABELS.get(env, env.replace("_", " ").title())


def method_label(method: str, agent: bool = True) -> str:
    """'sac-ce-oracle' -> 'SAC-CE (oracle)'; 'sac-ae-ensemble' -> 'SAC-AE (NN)'; 'sac' -> 'SAC'.
    With ``agent=False`` the agent prefix is dropped ('CE (oracle)')."""
    name, expansion, model = parse_method(method)
    out = name.upper()
    if expansion != "none":
        out = f"{out}-{_EXPANSION[expansion]}" if agent else _EXPANSION[expansion]
    if model is not None:
        out += f" ({_MODEL.get(model, model)})"
    return out
