"""Response of packings along their modes (layer 6): the quartic analysis of Sec. III B-C
(Eqs. 20-23, Appendix A) in :mod:`.quartic`.
"""
from . import quartic

__all__ = ["quartic"]
