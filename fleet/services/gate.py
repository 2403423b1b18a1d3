"""The gate: which detector a robot runs after an onboarding job, and why.

All detectors are scored on the job's held-out share with the same TaskNet proposals and the
same bootstrap resamples (perception_common/yardstick.py). The new adapter becomes champion
only if:

1. its full-curve mAP beats the recalibrated TaskNet's by more than the share's bootstrap
   noise (the lower end of the paired 95 % interval of the difference is above 0);
2. it beats the current champion the same way (when there is one);
3. its BFD at its operating point is no higher than the recalibrated TaskNet's at the same TP
   rate (or its TP rate is higher at the same BFD), beyond the noise: refused when, over the
   same resamples, its BFD excess at the same TP count is above 0 (the interval's lower end).

Otherwise the robot runs the recalibrated TaskNet, unless its current champion is an adapter
that still passes rules 1 and 3 on this share: then that champion stays and the new adapter is
kept as a plain version. Exactly one version is registered per job: the adapter, or (when the
robot is to run it) the recalibrated TaskNet.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from perception_common.yardstick import Scored, paired_difference

ADAPTER, RECALIBRATED = "adapter", "recalibrated"


@dataclass
class Contender:
    """One detector on the held-out share: its match outcomes and operating threshold."""

    scored: Scored
    threshold: float
    kind: str = ""
    version: int | None = None


@dataclass
class GateDecision:
    register: str  # ADAPTER or RECALIBRATED: which detector becomes this job's version
    promote: bool  # whether that version becomes the robot's champion
    reason: str  # one line for the alias history and the job status
    reasons: list[str] = field(default_factory=list)  # every rule's outcome
    figures: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


def _beats(a: Contender, b: Contender, weights: np.ndarray) -> tuple[bool, dict]:
    d = paired_difference(a.scored, b.scored, weights)
    return bool(d["lo"] > 0), d


def _passes_floor(c: Contender, recal: Contender, weights: np.ndarray, name: str) -> tuple[bool, list[str], dict]:
    beats, d = _beats(c, recal, weights)
    bfd_ok, bfd = c.scored.bfd_no_worse_than(recal.scored, c.threshold, weights)
    reasons = [f"{name} full-curve mAP {c.scored.map_full():.1f} vs recalibrated TaskNet {recal.scored.map_full():.1f}: "
               f"{d['diff']:+.1f} [{d['lo']:+.1f}, {d['hi']:+.1f}] -> {'beats' if beats else 'within the noise or worse'}",
               f"{name} BFD {bfd['bfd']:.1f} at TP {bfd['tp']:.1f} (recalibrated at that TP: BFD {bfd['other_bfd_at_tp']:.1f}, "
               f"at that BFD: TP {bfd['other_tp_at_bfd']:.1f}; excess [{bfd['bfd_excess_lo']:+.1f}, "
               f"{bfd['bfd_excess_hi']:+.1f}]) -> {'ok' if bfd_ok else 'too many phantom doors'}"]
    return beats and bfd_ok, reasons, {"vs_recal": d, "bfd": bfd}


def decide(adapter: Contender, recal: Contender, champion: Contender | None, weights: np.ndarray) -> GateDecision:
    """Apply the rules of the module docstring. ``weights``: bootstrap rows [B, n_images] of
    the held-out share (the same images every contender was scored on)."""
    adapter_ok, reasons, fig = _passes_floor(adapter, recal, weights, "adapter")
    figures = {"adapter": fig}
    champ_ok = beats_champion = False
    if champion is not None:
        beats_champion, d = _beats(adapter, champion, weights)
        figures["vs_champion"] = d
        reasons.append(f"adapter vs champion v{champion.version} ({champion.kind}): {d['diff']:+.1f} "
                       f"[{d['lo']:+.1f}, {d['hi']:+.1f}] -> {'beats' if beats_champion else 'within the noise or worse'}")
        if champion.kind != "recalibrated_tasknet":  # an adapter champion must still clear the floor to stay
            champ_ok, more, figures["champion"] = _passes_floor(champion, recal, weights, f"champion v{champion.version}")
            reasons += more
    if adapter_ok and (champion is None or not champ_ok or beats_champion):
        return GateDecision(ADAPTER, True, "adapter beats the recalibrated TaskNet over the full curve"
                            + (" and the champion" if champ_ok else ""), reasons, figures)
    if champ_ok:
        return GateDecision(ADAPTER, False, f"champion v{champion.version} stays: the adapter does not beat it"
                            if adapter_ok else f"adapter refused; champion v{champion.version} still beats the "
                            "recalibrated TaskNet", reasons, figures)
    return GateDecision(RECALIBRATED, True, "no adapter beats the recalibrated TaskNet: the robot runs it", reasons, figures)
