"""dimreturn: value expansion (critic expansion, actor expansion, Retrace) in JAX, with the
simulator as oracle model and a learned ensemble, for the paper *Diminishing Return of Value
Expansion Methods* (Palenicek et al.)."""

__version__ = "0.1.0"
