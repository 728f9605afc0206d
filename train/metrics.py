"""Reading the safety filter's per-agent info entry, shared by training statistics and evaluation.

``SafetyFilterWrapper`` adds ``infos[agent]["filter"]`` to every filtered agent-step. A step is
an *intervention* when the filter says so (``intervened``) or, if it does not, when the
correction ``|a_safe - a_nominal|`` exceeds :data:`INTERVENTION_TOLERANCE` (in normalised
action units, the ``[-1, 1]^m`` Box). The reader lives beside the episode loop
(:mod:`agents.episode`); training imports it from here.
"""

from agents.episode import INTERVENTION_TOLERANCE, FilterReadout, filter_readout

__all__ = ["INTERVENTION_TOLERANCE", "FilterReadout", "filter_readout"]
