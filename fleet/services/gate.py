"""The gate: which detector a robot runs after an onboarding job, and why.

The robot acts on the detections above its threshold, so what it feels is the operating
curve: correct-class TP against BFD (phantom doors), summarised as TP@BFD
(perception_common/yardstick.py). All detectors are scored on the job's held-out share with
the same TaskNet proposals and the same bootstrap resamples. The **fallback** is the best
nothing-learnt detector chosen on the pool (fleet/services/fallback.py): the recalibrated
TaskNet, with the dual decoding when that wins there. The new adapter becomes champion only if:

1. its TP@BFD beats the fallback's by more than the share's bootstrap noise (the lower end of
   the paired 95 % interval of the difference is above 0);
2. its full-curve mAP is not worse than the fallback's beyond the noise (the upper end of the
   paired interval is not below 0);
3. against the current champion, when that is an adapter, rules 1 and 2 hold the same way.

Otherwise the robot runs the fallback, unless its current champion is an adapter that still
passes rules 1 and 2 on this share: then that champion stays and the new adapter is kept as a
plain version. Exactly one version is registered per job: the adapter, or (when the robot is to
run it) the fallback.

Two guards stop an upload from blinding its robot (the share is the uploader's own labels: a
garbage upload made the old champion look worthless on it and put a detector that keeps
nothing in its place):

- **the quality floor** (``floor_failure``): no detector becomes the robot's that finds
  nothing: an operating threshold >= 1 (or not finite), no detection kept at it on the share,
  or, while the share has doors, none of the kept detections on a door (whatever its class).
  TP@BFD 0 alone is not below the floor: a detector that finds every door but has phantom
  doors in over 8 % of the frames has TP@BFD 0 and is still better than none, and one that
  finds the doors with the wrong class still tells the robot where they are; an adapter with
  TP@BFD 0 never passes rule 1 anyway.
- **the trusted frames** (``Trusted``): the held-out frames of the robot's earlier uploads that
  produced a promoted champion (adapter_registry/datasets.py). Those labels have already
  shaped what the robot runs, and a new upload cannot change them. A new version replaces the
  champion only if, on those frames too, it clears the floor and is not worse than the
  champion beyond the noise (the upper ends of the paired intervals of TP@BFD and full-curve
  mAP are not below 0). So a worse candidate never replaces a better champion, whatever the
  new share says.
- **the best-ever champion** (``Trusted.former``): losses within the noise against the current
  champion would add up over rounds, so a candidate is also judged against the best champion
  the robot has had: its former champions (the newest few the alias pointed to, and the
  best-ever the current champion's gate recorded; fleet/services/former_champions.py) are
  re-scored on the current trusted frames (they grow with every promotion), the best of them
  and the champion on TP@BFD (then full-curve mAP) is the best-ever, and the candidate must
  not be worse than it beyond the noise either. Each comparison is measured against one fixed
  reference, so the running detector stays within one comparison's noise of the best it had.

When neither the adapter nor the fallback may replace the champion, the champion stays and
the adapter is kept as a plain version; with no champion and nothing above the floor, nothing
is promoted (the robot keeps its TaskNet). ``GateDecision.figures`` holds every detector's curve figures (TP@BFD with
its interval, the TP at each BFD budget, door AP, full-curve mAP, class accuracy) and the paired
comparisons; the worker stores them in the version's ``metrics.gate``.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from perception_common.yardstick import (
    BFD_BUDGETS,
    Scored,
    curve_summary,
    interval,
    paired_difference,
    paired_tp_at_bfd,
)

__all__ = ["ADAPTER", "RECALIBRATED", "Contender", "Trusted", "GateDecision", "curve_figures", "compare",
           "floor_failure", "decide"]

ADAPTER, RECALIBRATED = "adapter", "recalibrated"  # RECALIBRATED: the fallback is registered


@dataclass
class Contender:
    """One detector on the held-out share: its match outcomes and operating threshold."""

    scored: Scored
    threshold: float
    kind: str = ""
    version: int | None = None
    label: str = ""  # how the reasons name it ("" : from its kind)

    @property
    def name(self) -> str:
        return self.label or {"recalibrated_tasknet": "recalibrated TaskNet"}.get(self.kind, self.kind or "detector")


@dataclass
class Trusted:
    """The job's adapter and fallback and the current champion on the robot's trusted frames
    (see the module docstring), with those frames' bootstrap rows; ``former``: the robot's
    earlier champions on the same frames (the best-ever is among them or is the champion)."""

    adapter: Contender
    fallback: Contender
    champion: Contender
    weights: np.ndarray
    former: list[Contender] = field(default_factory=list)

    def best_ever(self) -> Contender:
        """The best of the champion and the former champions on these frames: TP@BFD, then
        full-curve mAP; the current champion on a tie."""
        return max([self.champion, *self.former], key=lambda c: (c.scored.tp_at_bfd_summary(), c.scored.map_full()))


@dataclass
class GateDecision:
    register: str  # ADAPTER or RECALIBRATED: which detector becomes this job's version
    promote: bool  # whether that version becomes the robot's champion
    reason: str  # one line for the alias history and the job status
    reasons: list[str] = field(default_factory=list)  # every rule's outcome
    figures: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


def curve_figures(c: Contender, weights: np.ndarray) -> dict:
    """One detector's figures on the share: TP@BFD with its interval, the best TP at each BFD
    budget, the curve, door AP, full-curve mAP with its interval, class accuracy, its operating
    point."""
    s = c.scored
    figs, _ = curve_summary(s, weights)
    lo, hi = interval(s.map_full(weights))
    figs.update(kind=c.kind, threshold=c.threshold, map_full=s.map_full(), map_full_lo=lo, map_full_hi=hi,
                tp_at_budget=dict(zip((str(b) for b in BFD_BUDGETS), s.tp_at_bfd_rows().tolist())),
                operating_point=s.indicators(c.threshold))
    if c.version is not None:
        figs["version"] = c.version
    return figs


def compare(a: Contender, b: Contender, weights: np.ndarray) -> tuple[bool, str, dict]:
    """Rules 1 and 2 for ``a`` against ``b`` -> (a wins, one reason line, the paired figures)."""
    tp, mp = paired_tp_at_bfd(a.scored, b.scored, weights), paired_difference(a.scored, b.scored, weights)
    tp_wins, map_worse = bool(tp["lo"] > 0), bool(mp["hi"] < 0)
    if tp_wins and not map_worse:
        verdict = "beats it"
    elif not tp_wins:
        verdict = ("TP@BFD within the noise or worse" + (" (full-curve mAP higher, but the robot acts at its threshold)"
                                                         if mp["lo"] > 0 else ""))
    else:
        verdict = "full-curve mAP worse beyond the noise"
    line = (f"{a.name} vs {b.name}: TP@BFD {a.scored.tp_at_bfd_summary():.1f} vs {b.scored.tp_at_bfd_summary():.1f}, "
            f"{tp['diff']:+.1f} [{tp['lo']:+.1f}, {tp['hi']:+.1f}]; full-curve mAP {mp['diff']:+.1f} "
            f"[{mp['lo']:+.1f}, {mp['hi']:+.1f}] -> {verdict}")
    return tp_wins and not map_worse, line, {"tp_at_bfd": tp, "map_full": mp, "wins": tp_wins and not map_worse}


def floor_failure(c: Contender) -> str | None:
    """Why ``c`` finds nothing on its image set (the quality floor), or None when it does."""
    if not math.isfinite(c.threshold) or c.threshold >= 1.0:
        return f"its operating threshold {c.threshold:.17g} keeps no detection"
    counts = c.scored.indicator.counts(c.threshold)
    if not sum(v for k, v in counts.items() if k != "ignored"):
        return f"it keeps no detection at its threshold {c.threshold:.3g}"
    if c.scored.indicator.n_gt and not counts["tp"] + counts["fp"]:  # every box it keeps is a phantom door
        return f"it keeps no door at its threshold {c.threshold:.3g}, only background"
    return None


def decide(adapter: Contender, fallback: Contender, champion: Contender | None, weights: np.ndarray,
           trusted: Trusted | None = None) -> GateDecision:
    """Apply the rules of the module docstring. ``weights``: bootstrap rows [B, n_images] of
    the held-out share (the same images every contender was scored on); ``trusted``: the
    contenders on the robot's trusted frames (None: it has none yet)."""
    adapter = replace(adapter, label=adapter.label or "adapter")
    adapter_ok, line, paired = compare(adapter, fallback, weights)
    reasons = [line]
    figures = {"adapter": curve_figures(adapter, weights), "fallback": curve_figures(fallback, weights),
               "adapter_vs_fallback": paired, "fallback_name": fallback.name}
    floor = {ADAPTER: floor_failure(adapter), RECALIBRATED: floor_failure(fallback)}
    figures["floor"] = floor
    reasons += [f"quality floor: {c.name} refused: {floor[k]}" for k, c in ((ADAPTER, adapter), (RECALIBRATED, fallback))
                if floor[k]]
    adapter_ok = adapter_ok and floor[ADAPTER] is None
    champ_ok = beats_champion = False
    holds = {ADAPTER: True, RECALIBRATED: True}
    if champion is not None:
        champion = replace(champion, label=champion.label or f"champion v{champion.version} ({champion.kind})")
        beats_champion, line, figures["adapter_vs_champion"] = compare(adapter, champion, weights)
        reasons.append(line)
        if champion.kind != "recalibrated_tasknet":  # an adapter champion must still clear the floor to stay
            champ_ok, line, figures["champion_vs_fallback"] = compare(champion, fallback, weights)
            figures["champion"] = curve_figures(champion, weights)
            reasons.append(line)
        if trusted is not None:
            holds = _on_trusted(trusted, champion.label, reasons, figures)
    if adapter_ok and (champion is None or not champ_ok or beats_champion) and holds[ADAPTER]:
        return GateDecision(ADAPTER, True, f"adapter beats the {fallback.name} at the operating curve (TP@BFD)"
                            + (" and the champion" if champ_ok else "")
                            + (" and holds on the trusted frames" if trusted is not None and champion is not None else "")
                            + _best_ever_too(figures),
                            reasons, figures)
    if champ_ok:
        why = (f"the adapter is {_trusted_why(figures, ADAPTER)}" if adapter_ok and beats_champion
               else "the adapter does not beat it")
        return GateDecision(ADAPTER, False, f"champion v{champion.version} stays: {why}"  # type: ignore[union-attr]
                            if adapter_ok else f"adapter refused ({_why(reasons[0])}); champion v{champion.version} "  # type: ignore[union-attr]
                            f"still beats the {fallback.name}", reasons, figures)
    if floor[RECALIBRATED] is None and holds[RECALIBRATED]:
        return GateDecision(RECALIBRATED, True, f"no adapter beats the {fallback.name}: the robot runs it (adapter: "
                            f"{_why(reasons[0])})", reasons, figures)
    refused = "; ".join(f"{name}: {why}" for name, why in (
        ("adapter", floor[ADAPTER] or (None if adapter_ok else _why(reasons[0])) or _trusted_why(figures, ADAPTER)),
        (fallback.name, floor[RECALIBRATED] or _trusted_why(figures, RECALIBRATED))))
    if champion is not None:
        return GateDecision(ADAPTER, False, f"champion v{champion.version} stays: no better detector ({refused})",
                            reasons, figures)
    return GateDecision(ADAPTER, False, f"nothing promoted: no detector clears the quality floor ({refused})",
                        reasons, figures)


def _on_trusted(trusted: Trusted, champion_label: str, reasons: list[str], figures: dict) -> dict[str, bool]:
    """Whether the adapter and the fallback may replace the champion as far as the trusted
    frames go: above the floor there and not worse beyond the noise than the champion, nor
    than the best-ever champion when that is a former one."""
    w, champ = trusted.weights, replace(trusted.champion, label=champion_label)
    best = trusted.best_ever()
    best = champ if best is trusted.champion else replace(best, label=best.label or f"best-ever champion v{best.version}")
    figs: dict = {"n_images": int(w.shape[1]), "champion": curve_figures(champ, w),
                  "best_ever": {**curve_figures(best, w), "current": best is champ},
                  "former": [{"version": c.version, "kind": c.kind, "tp_at_bfd": c.scored.tp_at_bfd_summary(),
                              "map_full": c.scored.map_full()} for c in trusted.former]}
    holds = {}
    for key, c in ((ADAPTER, replace(trusted.adapter, label=trusted.adapter.label or "adapter")),
                   (RECALIBRATED, trusted.fallback)):
        below = floor_failure(c)
        holds[key] = below is None
        for ref, name in ((champ, "champion"), *(((best, "best_ever"),) if best is not champ else ())):
            tp, mp = paired_tp_at_bfd(c.scored, ref.scored, w), paired_difference(c.scored, ref.scored, w)
            worse = bool(tp["hi"] < 0 or mp["hi"] < 0)
            holds[key] = holds[key] and not worse
            verdict = f"below the quality floor ({below})" if below else ("worse beyond the noise" if worse else "holds")
            reasons.append(f"on the {w.shape[1]} trusted frames: {c.name} vs {ref.name}: TP@BFD "
                           f"{c.scored.tp_at_bfd_summary():.1f} vs {ref.scored.tp_at_bfd_summary():.1f}, {tp['diff']:+.1f} "
                           f"[{tp['lo']:+.1f}, {tp['hi']:+.1f}]; full-curve mAP {mp['diff']:+.1f} [{mp['lo']:+.1f}, "
                           f"{mp['hi']:+.1f}] -> {verdict}")
            figs[f"{key}_vs_{name}"] = {"tp_at_bfd": tp, "map_full": mp, "floor": below, "holds": below is None and not worse}
        figs[f"{key}_holds"] = holds[key]
    figures["trusted"] = figs
    return holds


def _best_ever_too(figures: dict) -> str:
    best = (figures.get("trusted") or {}).get("best_ever") or {}
    return "" if not best or best.get("current") else f" (and against the best-ever champion v{best.get('version')})"


def _trusted_why(figures: dict, key: str) -> str:
    """Which trusted-frames comparison refused ``key``: the champion's, the best-ever's or both."""
    trusted = figures.get("trusted") or {}
    failed = [name for name in ("champion", "best_ever") if (trusted.get(f"{key}_vs_{name}") or {}).get("holds") is False]
    best = f"the best-ever champion v{(trusted.get('best_ever') or {}).get('version')}"
    than = {("champion",): "the champion", ("best_ever",): best, ("champion", "best_ever"): f"the champion and {best}"}
    return "worse on the trusted frames" + (f" than {than[tuple(failed)]}" if tuple(failed) in than else "")


def _why(line: str) -> str:
    """The comparison figures and verdict of a reason line, without the names."""
    return line.split(": ", 1)[1] if ": " in line else line
