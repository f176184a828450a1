"""SGIA's verdicts as enums (never parsed from strings): what decided a pair's or a loop
edge's scale, and what a scale solve came to.  Both are ``str`` enums, so they compare equal
to, and are written to JSON as, their values."""

from __future__ import annotations

from enum import Enum

__all__ = ["Decision", "SolveStatus"]


class Decision(str, Enum):
    """The ``source`` of SGIA's diagnostics of one pair or loop edge."""

    __str__ = str.__str__            # str() and f-strings give the value

    GROUND = "ground"                  #: the ratio of the chunks' camera heights
    GROUND_WIDTH = "ground+width"      #: fused with the ratio of their road widths
    BRIDGE = "bridge"                  #: chunk a has no ground: anchored on an earlier chunk's
    GLOBAL = "global"                  #: the global solve's scale
    ONLINE = "online"                  #: the fixed-lag window solve's scale
    CHAIN = "committed chain"          #: a loop edge in online mode: the committed chain's scale
    PENDING = "pending solve"          #: a loop edge in global mode before the solve answers it
    REJECTED = "rejected"              #: a loop edge dropped (the gate, or the solve outvoted it)
    FALLBACK = "fallback"              #: no usable invariant: the host's transform is kept (``reason``)
    ERROR = "error"                    #: SGIA failed; the exception went to the hook's guard

    @property
    def kept_host(self) -> bool:
        """SGIA gave the host's transform back (no usable invariant, or a failure)."""
        return self in (Decision.FALLBACK, Decision.ERROR)


class SolveStatus(str, Enum):
    """What a (global, loop or window) scale solve came to."""

    __str__ = str.__str__            # str() and f-strings give the value

    GLOBAL = "global"                                     #: the joint robust solve ran
    NO_INVARIANT = "host chain (no invariant)"            #: no chunk has an invariant: the host's chain
    ONE_INVARIANT = "host chain (one invariant)"          #: one chunk has one: nothing to anchor against
    FIXED_CHAIN = "fixed chain"                           #: a window whose every chunk is already fixed

    @property
    def host_chain(self) -> bool:
        """The solve kept the host's own pair scales, bit for bit (no invariant, or one)."""
        return self in (SolveStatus.NO_INVARIANT, SolveStatus.ONE_INVARIANT)
